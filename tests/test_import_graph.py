"""The modules of controlvla_jax form a layered graph: no import cycle between any two modules,
and the layering rules of docs/code_layout.md hold between its packages.

The graph is read from the source with `ast` (nothing is imported). Every import counts, the ones
inside functions (lazy imports) too: a cycle kept from failing by a function-level import is
still a cycle. Two levels are checked: modules (`controlvla_jax.models.attention`), and the
package's direct children (`models`, `config`), which the layering rules speak of.
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "controlvla_jax"
BENCHMARKS = ROOT.parent / "benchmarks"

# (importer, imported) -> forbidden. Each rule is written in docs/code_layout.md.
LAYERS = {
  "models": {"data", "training", "serving", "sim", "studies"},
  "data": {"models", "training", "serving", "sim", "studies"},
  "sim": {"studies"},
  "bench": {"studies"},
}


def _modules(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
  """{dotted module name: path} of every module of the package (a package by its __init__)."""
  out = {}
  for path in root.rglob("*.py"):
    rel = path.relative_to(root.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    out[".".join(parts)] = path
  return out


def _imported(tree: ast.AST, package: str) -> set[str]:
  """Every module named by an import in `tree`, read in `package` (for relative imports): for
  `from a.b import c`, both a.b and a.b.c (c may be a module or a name in a.b)."""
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


def module_graph(root: pathlib.Path = ROOT) -> dict[str, set[str]]:
  """{module: the package's modules it imports}. `from pkg import mod` names pkg.mod, not pkg's
  __init__; an import of a name defined in a module names that module."""
  modules = _modules(root)

  def owner(name: str) -> str | None:
    while name and name not in modules:
      name = name.rpartition(".")[0]
    return name or None

  graph = {}
  for name, path in modules.items():
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for target in _imported(ast.parse(path.read_text(), str(path)), package):
      if target.split(".")[0] == root.name:
        found.add(target if target in modules else owner(target))
    graph[name] = found - {None, name}
  return graph


def import_graph(root: pathlib.Path = ROOT) -> dict[str, set[str]]:
  """{child: the other children it imports} over the package's direct children."""
  graph: dict[str, set[str]] = {}
  for module, targets in module_graph(root).items():
    parts = module.split(".")
    if len(parts) < 2:  # controlvla_jax/__init__.py
      continue
    nodes = {t.split(".")[1] for t in targets if len(t.split(".")) > 1}
    graph.setdefault(parts[1], set()).update(nodes - {parts[1]})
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
  assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]


def test_the_graph_sees_lazy_and_module_level_imports():
  graph = module_graph()
  assert "controlvla_jax.models.attention" in graph["controlvla_jax.models.denoiser"]
  # A function-level import (the trainer, imported where a run trains):
  assert "controlvla_jax.training.trainer" in graph["controlvla_jax.studies.runs"]
  # `from controlvla_jax.studies import grid` names the module, not the package's __init__:
  assert "controlvla_jax.studies.grid" in graph["controlvla_jax.studies.rerun"]
  assert {"models", "training", "serving", "sim", "studies", "text", "weights"} <= set(
    import_graph()
  )


def test_no_two_modules_import_each_other_even_through_others():
  cycle = find_cycle(module_graph())
  assert cycle is None, "import cycle between modules: " + " -> ".join(cycle)


def test_the_package_graph_has_no_cycles():
  cycle = find_cycle(import_graph())
  assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)


def test_each_layer_imports_nothing_above_it():
  graph = import_graph()
  broken = {
    src: sorted(graph[src] & banned) for src, banned in LAYERS.items() if graph[src] & banned
  }
  assert not broken, f"layering rules broken (package -> what it must not import): {broken}"


def test_nothing_in_the_package_reaches_into_benchmarks_or_private_jax():
  scripts = {p.stem for p in BENCHMARKS.glob("*.py")}
  for name, path in _modules().items():
    text = path.read_text()
    tree = ast.parse(text, str(path))
    found = _imported(tree, name.rpartition(".")[0])
    assert not {m for m in found if m.split(".")[0] in scripts}, f"{name} imports benchmarks/"
    assert not {m for m in found if m.startswith("jax._src")}, f"{name} imports jax._src"
    assert "sys.path" not in text, f"{name} edits sys.path"
