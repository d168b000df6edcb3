"""The packages of controlvla_jax form a layered graph: no import cycles between them, and the
model code depends on none of the pipeline, training, serving or simulation code.

The graph is read from the source with `ast` (nothing is imported), at the level of the
package's direct children: `controlvla_jax/models/` is one node, `controlvla_jax/config.py`
another. Every import counts, the ones inside functions (lazy imports) too.
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "controlvla_jax"
MODELS_MUST_NOT_IMPORT = {"data", "training", "serving", "sim"}


def _node(module: str) -> str | None:
  """'controlvla_jax.models.attention' -> 'models'; None outside the package or for its root."""
  parts = module.split(".")
  return parts[1] if parts[0] == ROOT.name and len(parts) > 1 else None


def _imported(tree: ast.AST, package: str) -> set[str]:
  """Every module named by an import in `tree`, read in `package` (for relative imports)."""
  out = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      out |= {a.name for a in node.names}
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        parts = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(parts + ([base] if base else []))
      out |= {base} | {f"{base}.{a.name}" for a in node.names}
  return out


def import_graph(root: pathlib.Path = ROOT) -> dict[str, set[str]]:
  """{node: the other nodes it imports} over the package's direct children."""
  graph: dict[str, set[str]] = {}
  children = {p.stem for p in root.iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()}
  for path in root.rglob("*.py"):
    rel = path.relative_to(root.parent).with_suffix("")
    package = ".".join(rel.parts[:-1])
    source = _node(package if rel.name == "__init__" else ".".join(rel.parts))
    if source is None:  # controlvla_jax/__init__.py
      continue
    targets = {_node(m) for m in _imported(ast.parse(path.read_text(), str(path)), package)}
    graph.setdefault(source, set()).update(t for t in targets if t in children and t != source)
  return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One cycle as [a, b, ..., a], or None when the graph is acyclic (depth-first search)."""
  state: dict[str, str] = {}  # "open" while on the current path, then "done"
  path: list[str] = []

  def visit(node: str) -> list[str] | None:
    state[node] = "open"
    path.append(node)
    for nxt in sorted(graph.get(node, ())):
      if state.get(nxt) == "open":
        return path[path.index(nxt) :] + [nxt]
      if nxt not in state and (cycle := visit(nxt)):
        return cycle
    state[node] = "done"
    path.pop()
    return None

  for node in sorted(graph):
    if node not in state and (cycle := visit(node)):
      return cycle
  return None


def test_the_cycle_finder_finds_a_cycle_and_passes_a_layered_graph():
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
  assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_sees_lazy_and_module_level_imports():
  graph = import_graph()
  assert {"models", "training", "serving", "sim", "text", "weights"} <= set(graph)
  assert "models" in graph["training"]  # module-level imports
  assert "training" in graph["sim"]  # imported only inside functions (sim/study.py)


def test_the_package_graph_has_no_cycles():
  graph = import_graph()
  cycle = find_cycle(graph)
  assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)


def test_models_import_nothing_of_data_training_serving_or_sim():
  graph = import_graph()
  assert not graph["models"] & MODELS_MUST_NOT_IMPORT, sorted(graph["models"])
