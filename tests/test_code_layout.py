"""The layout docs follow the tree: README's Layout block names every module and package of
controlvla_jax (and every module of each package on its line), and every top-level folder;
docs/code_layout.md's layer table names every direct child of the package once, and no child
imports a layer below it in the table."""

import importlib.util
import pathlib
import re

REPO = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location(
  "import_graph", pathlib.Path(__file__).with_name("test_import_graph.py")
)
_graph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_graph)
import_graph = _graph.import_graph
PACKAGE = REPO / "controlvla_jax"


def _children() -> dict[str, list[str]]:
  """{direct child: the stems of its modules ([] for a module)}."""
  out = {}
  for p in PACKAGE.iterdir():
    if p.suffix == ".py" and p.stem != "__init__":
      out[p.stem] = []
    elif (p / "__init__.py").exists():
      mods = [q.stem for q in p.glob("*.py") if q.stem != "__init__"]
      out[p.name] = mods + [q.name for q in p.iterdir() if (q / "__init__.py").exists()]
  return out


def _readme_entries() -> dict[str, str]:
  """{'types.py' or 'models/': its text, continuation lines included} of README's Layout block."""
  text = (REPO / "README.md").read_text()
  block = re.search(r"## Layout\n\n```\n(.*?)```", text, re.S).group(1)
  entries, name = {}, None
  for line in block.splitlines():
    if m := re.match(r" {0,2}(\S+(?:\.py|\.sh|/))\s", line + " "):
      name = m.group(1)
      entries[name] = line
    elif name:
      entries[name] += " " + line
  return entries


def test_the_readme_layout_names_every_module_of_the_package():
  entries = _readme_entries()
  for child, modules in _children().items():
    key = f"{child}/" if modules else f"{child}.py"
    assert key in entries, f"README's Layout does not name controlvla_jax/{key}"
    missing = [m for m in modules if not re.search(rf"\b{m}\b", entries[key])]
    assert not missing, f"README's Layout line of {key} does not name {missing}"


def test_the_readme_layout_names_every_top_level_folder():
  entries = _readme_entries()
  folders = {p.name for p in REPO.iterdir() if p.is_dir() and not p.name.startswith(".")}
  folders -= {"controlvla_jax", "build", "dist"} | {p.name for p in REPO.glob("*.egg-info")}
  folders -= _ignored(folders)  # what runs write (runs/, outputs/): not the tree's
  named = {e.split("/")[0] for e in entries if e.endswith("/")}
  assert folders <= named, f"README's Layout does not name {sorted(folders - named)}"


def _ignored(folders: set[str]) -> set[str]:
  """The folders git ignores (.gitignore's /runs/, /outputs/...), by git itself where it can."""
  import subprocess

  try:
    out = subprocess.run(
      ["git", "check-ignore", *sorted(folders)], cwd=REPO, capture_output=True, text=True
    ).stdout
  except OSError:  # no git: the .gitignore's rooted folders
    text = (REPO / ".gitignore").read_text()
    return {line.strip("/") for line in text.splitlines() if line.startswith("/")}
  return {line.strip().rstrip("/") for line in out.splitlines()}


def _layers() -> list[set[str]]:
  text = (REPO / "docs" / "code_layout.md").read_text()
  table = re.search(r"\| layer \| nodes \| imports \|\n\| --- .*?\n((?:\|.*\n)+)", text).group(1)
  return [set(re.findall(r"`(\w+)`", row.split("|")[2])) for row in table.splitlines()]


def test_the_layer_table_names_every_child_once():
  layers = _layers()
  named = [n for layer in layers for n in layer]
  assert len(named) == len(set(named)), "a child is in two layers"
  assert set(named) == set(_children()), set(named) ^ set(_children())


def test_no_child_imports_a_layer_below_its_own():
  rank = {n: i for i, layer in enumerate(_layers()) for n in layer}
  graph = import_graph()
  up = {(a, b) for a, targets in graph.items() for b in targets if rank[b] > rank[a]}
  assert not up, f"imports of a later layer of docs/code_layout.md's table: {sorted(up)}"
