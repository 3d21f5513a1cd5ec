"""The benchmark: the paper's experiments and the project's extensions, run, tabulated and
plotted. `python benchmark.py SUBCOMMAND` (or `deeps-bench SUBCOMMAND`) calls bench.cli.main.

Modules, each depending only on those listed before it:
  experiments   methods, noise grids, shared points, the paper's reported values, the grid's Jobs
  runs          run folders, summary.json (finished or not), locks, loading runs, git commit
  stats         rliable wrappers: IQM and mean, probability of improvement, performance profile
  scores        a run's three scores: final evaluation, mean of the last 5, area under the curve
  claims        the paper's claims and their verdicts
  tables        the report's Markdown tables
  plots         the report's figures
  report        `report`: results/<experiment>.md and its figures
  mujoco        `report` of mujoco-distractors: per task and setting, in the task's return
  diagnostics   `diagnostics`: results/<experiment>-metric.md and .png
  options       the subcommands' options (flags, defaults, help)
  local         the local launcher (a pool of worker processes)
  slurm         the Slurm launcher (a submitit job array)
  check         `check`: same-seed short runs at each commit of the tables -> results/commit-check.md
  timing        timers and the machine's floors of the speed measurement
  speed         `speed`: results/speed.md (programs it runs: speed_programs/)
  cli           the command line
"""
