# @package _global_
# Paper Fig. 11: cooperative (32-d situations, team memory, pessimistic min over sets of 5) minus
# collective (16-d targets ring, single-robot memory, plain nearest neighbour: set_size 1, as the
# paper's collective team does not use the Pessimistic Algorithm) over 1..30 robots x radius 1..9,
# 15 targets, 5 runs x 600 steps. Both memories hold 600 entries from robots re-drawing their
# action every step among 10 moving targets.
defaults:
  - /memory@experiment.memories.cooperative: team
  - /memory@experiment.memories.collective: team
  - /policy@experiment.policies.cooperative: lazy_q
  - /policy@experiment.policies.collective: lazy_q

experiment:
  name: fig11
  runner: lazyq_torch.experiments.fig11.run
  robots: ${range:1,31}
  radii: [1, 2, 3, 4, 5, 6, 7, 8, 9]
  n_runs: 5
  n_steps: 600
  memories:
    collective:
      n_steps: 600
      sim:
        n_robots: 1
  policies:
    cooperative:
      situation_dim: null
      set_size: 5
    collective:
      situation_dim: 16
      set_size: 1

sim:
  n_targets: 15
