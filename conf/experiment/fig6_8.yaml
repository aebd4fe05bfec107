# @package _global_
# Paper Figs. 6, 7, 8: center-of-gravity (no awareness) and A-CMOMMT over 1..30 robots x
# radius 1..9, 15 targets, mean of 5 runs of 600 steps, and their difference.
defaults:
  - /policy@experiment.policies.center_of_gravity: center_of_gravity
  - /policy@experiment.policies.acmommt: acmommt

experiment:
  name: fig6_8
  runner: lazyq_torch.experiments.fig6_8.run
  robots: ${range:1,31}
  radii: [1, 2, 3, 4, 5, 6, 7, 8, 9]
  n_runs: 5
  n_steps: 600

sim:
  n_targets: 15
