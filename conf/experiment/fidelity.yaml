# @package _global_
# A reproduction map of the paper's open choices (docs/fidelity.md,
# lazyq_torch/experiments/fidelity.py). One job = one *reading*: a value for every choice the
# paper leaves open (experiment.choices, each quoted below with the paper's text), overridden by
# the reading's entry of experiment.readings. Every job measures every claim of docs/reproduction.md
# ("What reproduces") with its 95% interval (paired worlds where the claim is a difference)
# and writes claims.csv; the multirun's end (a Hydra callback) gathers every job into
# <sweep dir>/results.csv, summary.md and one figure per claim.
#
#   lazyq -m experiment=fidelity                                      # every reading below, in turn
#   lazyq -m hydra/launcher=local experiment=fidelity                 # 2 jobs at a time (joblib)
#   lazyq -m hydra/launcher=slurm hydra.launcher.partition=cpu experiment=fidelity
#   lazyq -m hydra/launcher=ray_cluster experiment=fidelity
#   lazyq -m experiment=fidelity experiment.reading=base,k_1          # some readings
#   lazyq -m experiment=fidelity experiment.choices.set_size=1,3,5,10 experiment.reading=base
#                                                                     # a choice swept directly
#   python -m lazyq_torch.experiments.fidelity multirun/fidelity      # gather the table again
# `lazyq experiment=fidelity` (no -m) runs one reading (experiment.reading) and writes its table.
defaults:
  - /policy@experiment.policies.random: random
  - /policy@experiment.policies.center_of_gravity: center_of_gravity
  - /policy@experiment.policies.acmommt: acmommt
  - /memory@experiment.memories.team: team
  - override /policy: lazy_q
  - override /memory: single_robot
  - override /matcher: auto   # exact; the compiled kernel on CPU (the Fig. 4 200,000-entry self-join)

# Every reading is tested on the same worlds and explores from the same seeds (common random
# numbers): a difference between two readings is the choice's, not the draw's.
derive_seed: false

experiment:
  name: fidelity
  runner: lazyq_torch.experiments.fidelity.run
  reading: base          # a key of `readings`
  parts: [fig9, fig3, fig4, fig11]
  # A reading that changes none of the choices a part uses (e.g. the Fig. 11 team arena for
  # Fig. 9) skips that part: its claims are those of `base` (the table says "not affected").
  skip_unaffected: true
  n_bootstrap: 2000      # resamples of the bootstrap interval of a difference of standard deviations

  # ---- the choices the paper leaves open (the default is this repository's reading) ----
  choices:
    # Fig. 9 / Fig. 3 memories. "The lazy memories are obtained through an initial exploration
    # involving from 15 to 25 targets and a single robot." (6.2): no arena is given (the test
    # arena: "The maximum range for a target or a robot to be seen is 1 (arena radius is 5)").
    explore_arena_radius: 1.5
    # "During the sampling, the targets are fixed" (6.2, Fig. 9); the Fig. 3 memory (section 4)
    # only says "The lazy memory is built using a random action selection policy for the robots".
    explore_static_targets: true
    # "involving from 15 to 25 targets": drawn per memory, uniform in [n_targets_min, n_targets_max].
    n_targets_min: 15
    n_targets_max: 25
    # "The robot actions are rotation and forward move distance." / "random action selection (5%
    # chances of direction and orientation changes)": no range. Rotation / pi uniform in
    # [-max_rotation, max_rotation] (random exploration and the random baseline alike).
    max_rotation: 1.0
    # K: "the situation matcher always proposes a nearest situations set" (section 2): its size is not given.
    n_candidates: 10
    # k: "If a large number of situations are considered, then there must be at least one for
    # which the reward directly depends on the local situation" (section 5): no number.
    set_size: 5
    # w: "similarity(a,b) = sum_i^p |s_a(i) - s_b(i)|" is over situations; how the candidate's
    # action enters its set of similar situation-action pairs is not said.
    action_weight: 1.0
    # "Each sensor measures the distance to the nearest target. The sensor position around the
    # body gives the orientation." (3, 6.2): proximity 1 - d/range (0: nothing sensed),
    # distance d/range (1: nothing sensed; L1-identical to proximity), distance_zero (0: nothing).
    sensor_encoding: proximity
    # Fig. 11 team memory: "The lazy memory is obtained through an initial exploration (length
    # 120 iterations) involving 10 targets and 5 robots." (6.2): no arena.
    team_arena_radius: 3.0
    # The world's speeds: "targets moving randomly (5% probability of change of direction, maximum
    # speed less than the maximum robot speed)" (3): no values. The robots keep sim.robot_max_speed
    # (0.1); the targets' maximum speed is this fraction of it, in every world and exploration
    # (the static targets of the Fig. 9 / Fig. 3 explorations do not move at any speed).
    target_speed_ratio: 0.75
    # The center-of-gravity baseline: "a behavior that places it at the geographical center of the
    # sensed targets" (Fig. 6). How it gets there is not said: `centroid` moves at most the distance
    # to the centroid (it settles there), `full_speed` at the robot's full speed towards it (it
    # overshoots and comes back).
    cog_approach: centroid
    # ... and what it does when it senses nothing is not said: a random walk that re-draws its
    # action with this probability per step (0.05: the arcs of the random baseline; 1: a new
    # random action every step, the random policy's default and the Fig. 11 robots' exploration).
    cog_wander_p_change: 0.05
    # A-CMOMMT (Parker's force vectors, as far as a robot that only senses can run them): the
    # weight of the robots' repulsion against the targets' forces, and the weight of a target that
    # a sensed robot is nearer to. Neither is the paper's.
    acmommt_robot_weight: 1.0
    acmommt_shared_target_weight: 0.1

  # ---- the readings: each changes some choices (one at a time from `base`) ----
  readings:
    base: {}
    arena_2: {explore_arena_radius: 2.0}
    arena_3: {explore_arena_radius: 3.0}
    arena_5: {explore_arena_radius: 5.0}
    moving_targets: {explore_static_targets: false}
    targets_10: {n_targets_min: 10, n_targets_max: 10}
    rotation_quarter: {max_rotation: 0.25}
    K_5: {n_candidates: 5}
    K_20: {n_candidates: 20}
    k_1: {set_size: 1}
    k_10: {set_size: 10}
    w_quarter: {action_weight: 0.25}
    w_4: {action_weight: 4.0}
    encoding_distance_zero: {sensor_encoding: distance_zero}
    encoding_distance: {sensor_encoding: distance}   # = proximity under L1 (tested), not in the default sweep
    team_arena_2: {team_arena_radius: 2.0}
    team_arena_5: {team_arena_radius: 5.0}
    speed_25: {target_speed_ratio: 0.25}       # targets at 0.025 (robots at 0.1)
    speed_50: {target_speed_ratio: 0.5}
    speed_100: {target_speed_ratio: 1.0}       # as fast as the robots
    cog_full_speed: {cog_approach: full_speed}
    cog_wander_redraw: {cog_wander_p_change: 1.0}
    acmommt_robot_half: {acmommt_robot_weight: 0.5}
    acmommt_robot_double: {acmommt_robot_weight: 2.0}
    acmommt_shared_half: {acmommt_shared_target_weight: 0.05}
    acmommt_shared_double: {acmommt_shared_target_weight: 0.2}

  # ---- how each claim is measured ----
  fig9:                  # the paper's Fig. 9 setting
    n_robots: 10
    n_targets: 10
    arena_radius: 5.0
    n_steps: 1000
    n_runs: 20           # run r: its own memory and world r, shared by lazy Q and every baseline
    memory_sizes: [100, 900]   # the smallest and largest of the paper's 100..900
  fig3:
    memory_size: 10000
    n_memories: 4        # independent explorations (the interval is over memories)
    set_sizes: ${range:1,11}
    positive_set_size: 2 # positives are compared at k = 2 (at larger k both are ~0)
  fig4:
    readings: [base]     # the readings that run this (long) part: "all", or a list
    memory_sizes: [10000, 25000, 50000, 100000, 200000]  # the paper's 10,000 .. 200,000
    n_replicates: 2      # independent explorations per size (each size its own world and robot)
    set_size: 10
  fig11:                 # a reduced grid of the paper's 1..30 robots x radius 1..9 (see docs/fidelity.md)
    robots: [2, 5, 10, 20]
    radii: [2, 4, 6]
    n_runs: 8            # run r: its own pair of memories, the same worlds for both learners
    n_steps: 600
    n_targets: 15
    memories:            # the collective learner's memory: the team node with one robot for 600 steps
      collective:
        n_steps: 600
        sim:
          n_robots: 1

hydra:
  sweeper:
    params:
      experiment.reading: base,arena_2,arena_3,arena_5,moving_targets,targets_10,rotation_quarter,K_5,K_20,k_1,k_10,w_quarter,w_4,encoding_distance_zero,team_arena_2,team_arena_5,speed_25,speed_50,speed_100,cog_full_speed,cog_wander_redraw,acmommt_robot_half,acmommt_robot_double,acmommt_shared_half,acmommt_shared_double
  callbacks:
    fidelity_table:
      _target_: lazyq_torch.experiments.fidelity.GatherTable
