# @package _global_
# Paper Fig. 3: coherence vs set size k = 1..10 of a 10,000-entry memory: real, incoherent
# (measured) and analytic; our p+/p0/p- beside the paper's 0.210/0.578/0.212.
defaults:
  - override /memory: single_robot

experiment:
  name: fig3
  runner: lazyq_torch.experiments.fig3_4.run_fig3
  memory_size: 10000
  set_sizes: ${range:1,11}
  action_weight: 1.0
