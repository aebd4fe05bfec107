# @package _global_
# Paper Fig. 4: (memory - incoherent) coherence vs memory size 10,000..200,000 and k = 1..10.
# The exact self-joins run on `auto` (the compiled kernel on CPU; matcher=cdist, torch, is much
# slower there); matcher=kernel_ivf is the fast approximate option (recall@10 about 0.97 at
# 200,000 entries; timings in benchmarks/README.md), matcher=faiss_ivf
# the FAISS one. The memory: one robot per world (the paper's single-robot exploration), 100
# independent worlds explored side by side (2,000 steps each for 200,000 entries, where one world
# would take 200,000 sequential steps); the sizes are prefixes of it.
defaults:
  - override /memory: single_robot
  - override /matcher: auto

memory:
  sim:
    n_envs: 100

experiment:
  name: fig4
  runner: lazyq_torch.experiments.fig3_4.run_fig4
  memory_sizes: [10000, 25000, 50000, 100000, 200000]
  set_sizes: ${range:1,11}
  action_weight: 1.0
