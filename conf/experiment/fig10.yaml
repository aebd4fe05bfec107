# @package _global_
# Paper Fig. 10: trajectories of 10 lazy-learned robots (no awareness), 10 targets, radius 6.
defaults:
  - override /policy: lazy_q
  - override /memory: single_robot

experiment:
  name: fig10
  figure: fig10
  runner: lazyq_torch.experiments.fig2.run
  n_steps: 300

sim:
  n_robots: 10
  n_targets: 10
  arena_radius: 6.0
