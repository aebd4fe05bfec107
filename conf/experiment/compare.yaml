# @package _global_
# Default job: the selected `policy` next to center-of-gravity and A-CMOMMT on one setting
# (the paper's Fig. 9 setting: 10 robots, 10 targets, radius 5), runs batched in E.
defaults:
  - /policy@experiment.policies.center_of_gravity: center_of_gravity
  - /policy@experiment.policies.acmommt: acmommt

experiment:
  name: compare
  runner: lazyq_torch.experiments.compare.run
  n_runs: 20
  n_steps: 1000

sim:
  n_robots: 10
  n_targets: 10
  arena_radius: 5.0
