"""docs/results stays small: every clone pays for its binaries, and each study round adds some.

Videos are short WebM clips (sim/video.py) or PNG strips, never GIFs; the folder as a whole stays
under a budget. Raise the budget only with a reason in the commit (the kept priors are most of
it: two orbax checkpoints of about 3.9 MB, float32 weights that do not compress further).
"""

import pathlib

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "results"
BUDGET_MB = 20.0
CLIP_MB = 1.0  # one video


def _files() -> list[pathlib.Path]:
  return [p for p in RESULTS.rglob("*") if p.is_file()]


def test_docs_results_stays_under_its_budget():
  total = sum(p.stat().st_size for p in _files())
  largest = sorted(_files(), key=lambda p: -p.stat().st_size)[:5]
  assert total <= BUDGET_MB * 2**20, (
    f"docs/results holds {total / 2**20:.1f} MB, over its {BUDGET_MB} MB budget; the largest: "
    + ", ".join(f"{p.relative_to(RESULTS)} ({p.stat().st_size / 2**20:.1f} MB)" for p in largest)
  )


def test_videos_are_short_clips_not_gifs():
  assert not [p for p in _files() if p.suffix.lower() == ".gif"], "write videos as .webm clips"
  clips = [p for p in _files() if p.suffix in (".webm", ".mp4")]
  assert clips, "docs/results has no video clips: has the folder moved?"
  big = [str(p.relative_to(RESULTS)) for p in clips if p.stat().st_size > CLIP_MB * 2**20]
  assert not big, f"clips over {CLIP_MB} MB: {big}"
