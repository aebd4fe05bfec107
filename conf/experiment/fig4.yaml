# @package _global_
# Paper Fig. 4: (memory - incoherent) coherence vs memory size 10,000..200,000 and k = 1..10.
# The exact self-join at 200,000 entries takes minutes; matcher=kernel_ivf is the fast approximate option
# (recall@10 0.97 in ~11 s at 200,000 entries, benchmarks/README.md), matcher=faiss_ivf the FAISS one.
defaults:
  - override /memory: single_robot

experiment:
  name: fig4
  runner: lazyq_torch.experiments.fig3_4.run_fig4
  memory_sizes: [10000, 25000, 50000, 100000, 200000]
  set_sizes: ${range:1,11}
  action_weight: 1.0
