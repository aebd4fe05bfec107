# The CMOMMT world (docs/design.md §2); fields are lazyq_torch.sim.CMOMMT's arguments.
# n_envs, seed and device are set by the experiment and the top-level keys.
_target_: lazyq_torch.sim.CMOMMT
n_envs: 1
n_robots: 10
n_targets: 10
arena_radius: 5.0
sensor_range: 1.0
robot_max_speed: 0.1
target_max_speed: 0.075
p_turn: 0.05
n_sectors: 16
static_targets: false
allow_fast_targets: false
