"""The decisive study (configs/sim_decisive.py, issue 35): several priors and their check,
settings with headroom, lr and normalizer chosen on validation, every arm at its plateau, graded
appearance tests and both cameras, on the study machinery of studies/ (runs, priors, claims,
the shard queue, trials, significance, tables).

  schema.py     DecisiveConfig (a StudyConfig) and its Prior, Setting, Question; `check`
  selection.py  the rules, pure: tested step, plateau, grid point, headroom, prior wins
  decisions.py  what the trial lines have decided: curves, usable priors, points, settings
  plan.py       the cells in run order, as far as they are decided
  corpora.py    the corpora, the check tasks' sets and the few-shot sets per camera
  runs.py       the config of every run (priors, constant-lr fine-tunes), and training them
  flow.py       one cell end to end, and the shards' loop
  status.py     where each planned cell stands and the time left
  tables.py     the answer tables, from the trial lines
  report.py     the report section (and its figures, plots.py)
  plots.py      the dose-response and validation-curve figures
"""
