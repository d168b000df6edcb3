"""The experiments wing: the simulation study, the sweeps and the delay study, on top of the core
library and of sim/ (the simulator, collection and closed-loop evaluation). Nothing in the core
or in sim/ imports this package.

  variants.py      the study's arms and their labels
  study_config.py  StudyConfig (the schema of configs/sim_study.py) and its rules
  cells.py         the cells (task, demos, variant, seed) in run order, and their evaluations
  grid.py          one JSONL results file and its reader, shared by every runner
  trials.py        the study's trial lines (and the reruns' file)
  datasets.py      the study's data: collection, digests, demo lengths, rollout caps
  priors.py        pre-trained policies kept with the results
  runs.py          the configs of every run the study trains, and training them
  claims.py        flocks: a cell's claim, a run's training lock
  status.py        where each cell stands and the time left
  shard_queue.py   the queue the shards share
  runner.py        the study's stages, end to end
  rerun.py         one done cell trained again and compared trial by trial
  significance.py  CMH, cluster bootstrap, Holm: the tests the report gives
  tables.py        the report's tables and the figures it links, from the trial lines
  report.py        RESULTS.md from the results folder alone (no figures drawn)
  plots.py         the figures (a separate step)
  losses.py        training-loss curves kept with the results
  sweep.py         one-factor sweeps of a from-scratch policy (`controlvla sweep`)
  delay_study.py   execution modes x delays (sim/delayed.py)
  decisive/        the decisive study (configs/sim_decisive.py) on these pieces
"""
