"""The README's wire format is docs/wire_format.md's, word for word, and a client written from it
has what a paper-config server needs (`proprio_start`) and executes the reply's `targets`."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]


def section(text: str, heading: str, until: str = "\n### ") -> str:
  start = text.index(heading)
  return text[start : text.index(until, start + len(heading))]


def test_the_readme_wire_format_is_the_docs():
  readme, doc = (ROOT / "README.md").read_text(), (ROOT / "docs/wire_format.md").read_text()
  wire = section(doc, "### Wire format", "### Addition")
  assert section(readme, "### Wire format", "Object prompts in place of masks") == wire
  for key in ("`targets`", "`observation.proprio_start`", "`proprio`", "`frame_stride`"):
    assert key in wire, key
  code = lambda text: re.search(r"```python\n(.*?)```", section(text, "### A client"), re.S)[1]
  client = code(readme)
  assert client == code(doc)
  assert 'obs["proprio_start"]' in client and 'reply["targets"]' in client
