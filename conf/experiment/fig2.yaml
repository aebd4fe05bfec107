# @package _global_
# Paper Fig. 2: 4 randomly moving robots, 9 targets, arena radius 5, sensor range 1.
defaults:
  - override /policy: random

experiment:
  name: fig2
  figure: fig2
  runner: lazyq_torch.experiments.fig2.run
  n_steps: 300

sim:
  n_robots: 4
  n_targets: 9
  arena_radius: 5.0
