# @package _global_
# Paper Fig. 9: lazy Q (the `policy`) vs random, center-of-gravity and A-CMOMMT against memory
# size 100..900; 10 robots, 10 targets, radius 5, 1000 steps; 10 lazy runs (one memory each),
# 100 runs of each baseline. Memories: one robot among 15..25 static targets (memory=single_robot).
defaults:
  - /policy@experiment.policies.random: random
  - /policy@experiment.policies.center_of_gravity: center_of_gravity
  - /policy@experiment.policies.acmommt: acmommt
  - override /policy: lazy_q
  - override /memory: single_robot

experiment:
  name: fig9
  runner: lazyq_torch.experiments.fig9.run
  memory_sizes: ${range:100,1000,100}
  n_runs: 100
  n_runs_lazy: 10
  n_steps: 1000

sim:
  n_robots: 10
  n_targets: 10
  arena_radius: 5.0
