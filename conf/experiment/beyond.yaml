# @package _global_
# Beyond the paper (docs/beyond.md, lazyq_torch/experiments/beyond.py): every lazy variant of
# conf/policy/lazy_*.yaml against random, center-of-gravity and A-CMOMMT, mean and 95%
# t-interval, on two settings:
#   fig9:  the paper's Fig. 9 (10 robots, 10 targets, radius 5, 1000 steps); lazy run r uses its
#          own 900-entry memory (memory=single_robot: one robot, 15..25 static targets, radius-1.5
#          arena) and world r; baselines on n_runs_baselines worlds (the first n_runs shared).
#   fig11: the Fig. 11 grid (15 targets); each variant as cooperative (32-d, team memory) and as
#          its collective counterpart (16-d, single-robot memory, + fig11.collective overrides).
#          Default: a reduced grid (5 team sizes x 5 radii x 5 runs) because the full 30 x 9 grid
#          times 16 learners takes hours on 2 CPU cores; the paper's grid is
#          experiment.fig11.robots='${range:1,31}' experiment.fig11.radii=[1,2,3,4,5,6,7,8,9].
# Run one part with experiment.parts=[fig9] (or [fig11]).
defaults:
  - /policy@experiment.baselines.random: random
  - /policy@experiment.baselines.center_of_gravity: center_of_gravity
  - /policy@experiment.baselines.acmommt: acmommt
  - /policy@experiment.variants.lazy_q: lazy_q
  - /policy@experiment.variants.lazy_count: lazy_count
  - /policy@experiment.variants.lazy_dyna: lazy_dyna
  - /policy@experiment.variants.lazy_dyna_count: lazy_dyna_count
  - /policy@experiment.variants.lazy_dyna_pessimistic: lazy_dyna_pessimistic
  - /policy@experiment.variants.lazy_advantage: lazy_advantage
  - /policy@experiment.variants.lazy_grid: lazy_grid
  - /policy@experiment.variants.lazy_tiebreak: lazy_tiebreak
  - /policy@experiment.variants.lazy_coherence: lazy_coherence
  - /policy@experiment.variants.lazy_smooth: lazy_smooth
  - /policy@experiment.variants.lazy_smooth_count: lazy_smooth_count
  - /policy@experiment.variants.lazy_learned: lazy_learned
  - /memory@experiment.fig11.memories.cooperative: team
  - /memory@experiment.fig11.memories.collective: team
  - override /memory: single_robot

experiment:
  name: beyond
  runner: lazyq_torch.experiments.beyond.run
  parts: [fig9, fig11]
  fig9:
    n_robots: 10
    n_targets: 10
    arena_radius: 5.0
    memory_size: 900
    n_runs: 30            # lazy runs, one memory and one world each
    n_runs_baselines: 100 # baseline runs (the first n_runs are the lazy runs' worlds)
    n_steps: 1000
  fig11:
    robots: [1, 5, 10, 20, 30]
    radii: [1, 3, 5, 7, 9]
    n_runs: 5
    n_steps: 600
    n_targets: 15
    memories:             # as experiment=fig11: 600 entries each, explored with p_change = 1
      collective:
        n_steps: 600
        sim:
          n_robots: 1
    collective:           # how a variant's collective counterpart differs from the cooperative one
      default:
        situation_dim: 16
      lazy_q:             # the paper's Fig. 11 collective learner: no Pessimistic Algorithm (k = 1)
        situation_dim: 16
        set_size: 1
