"""TorchRL ``EnvBase`` over one batched CMOMMT simulator (docs/design.md §2).

E environments in one tensor step, R robots as one multi-agent group, laid out as TorchRL's
MARL environments (VMAS, PettingZoo wrappers) do it, so that TorchRL's multi-agent modules
(``MultiAgentMLP``), losses and collectors, and BenchMARL-style code, take it as it is:

============================== ============ ===========================================
key                            shape        what
============================== ============ ===========================================
("agents", "observation")      (E, R, 2S)   float32 situations (targets ring, robots ring) in [0, 1]
("agents", "action")           (E, R, 2)    float32 (rotation / pi in [-1, 1], forward / max speed in [0, 1])
("agents", "reward")           (E, R, 1)    float32 team reward ``sign(count_t - count_{t-1})``, same for every robot
done, terminated, truncated    (E, 1)       bool; never terminated, truncated after ``max_steps`` steps
"count"                        (E, 1)       int64 observed targets
"observed_fraction"            (E, 1)       float32 fraction of targets observed (the paper's measure per step)
============================== ============ ===========================================
"""

from __future__ import annotations

from typing import Optional, Union

import torch

try:
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Bounded, Categorical, Composite
    from torchrl.envs import EnvBase
except ImportError as err:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "lazyq_torch.envs.CMOMMTTorchRLEnv needs the optional dependency TorchRL: pip install 'lazyq_torch[envs]'"
    ) from err

from lazyq_torch.sim import CMOMMT, observed_fraction

TensorLike = Union[float, int, torch.Tensor]

GROUP = "agents"
"""The multi-agent group key (TorchRL's and VMAS's default name for one group of all agents)."""


class CMOMMTTorchRLEnv(EnvBase):
    """CMOMMT as a batched TorchRL environment: batch size (E,), one group of R robots.

    The keys and shapes are in the module docstring. The reward is per agent, (E, R, 1) under
    ``"agents"``, as VMAS and TorchRL's PettingZoo wrapper lay out a shared reward (TorchRL's
    multi-agent PPO tutorial and BenchMARL read ``("agents", "reward")``); every robot gets the
    team reward (the paper's global reward). ``done`` is per environment, (E, 1), at the root
    (expand it to ``("agents", "done")`` for a per-agent loss, as the tutorial does).

    Resets: ``_reset`` honours the ``"_reset"`` mask (E, 1): only the selected environments
    start their next episode (:meth:`CMOMMT.reset` with ``mask``); each environment counts its
    own steps for the truncation, so environments reset at different times truncate at
    different times.

    Seeding: the simulator's counter-based generator makes the initial state of environment
    ``e`` in episode ``k`` a function of ``(seed, k, e)`` alone. ``set_seed(s)`` makes the next
    full reset (no ``"_reset"``, or one selecting every environment) start episode 0 of seed
    ``s``, so ``env.set_seed(s); env.reset()`` gives the observations of ``CMOMMT(...,
    seed=s).reset()``, and the same rollout for the same actions; partial resets before it keep
    the current seed. Without ``set_seed``, the first reset is episode 0 of the constructor's
    ``seed``.

    Args:
        n_envs: E, environments stepped together.
        n_robots: R, the agents of the group.
        n_targets: M.
        arena_radius: the arena radius, as in :class:`lazyq_torch.sim.CMOMMT`
            (a float, or a tensor (E,) of per-environment radii).
        sensor_range: a float or a tensor (R,) (heterogeneous teams).
        robot_max_speed: a float or a tensor (R,).
        target_max_speed: the targets' speeds are uniform in [0, target_max_speed].
        p_turn: per-step probability that a target draws a new heading.
        n_sectors: S, sectors per sensing ring.
        static_targets: targets never move.
        seed: seed of the counter-based generator.
        allow_fast_targets: allow targets faster than the slowest robot.
        max_steps: steps per episode before ``truncated`` (and ``done``) becomes True.
        device: device of the simulator and of every tensor the environment returns.

    Attributes:
        sim: the underlying :class:`~lazyq_torch.sim.CMOMMT` with ``n_envs = E``.
        steps: (E,) int64, steps since each environment's last reset.
        group_map: ``{"agents": ["robot_0", ..., "robot_{R-1}"]}`` (TorchRL's MARL convention).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = CMOMMTTorchRLEnv(n_envs=8, n_robots=3, n_targets=4, max_steps=50)
        >>> check_env_specs(env)  # doctest: +SKIP
        >>> rollout = env.rollout(10)
        >>> rollout["agents", "observation"].shape, rollout["next", "agents", "reward"].shape
        (torch.Size([8, 10, 3, 32]), torch.Size([8, 10, 3, 1]))
    """

    def __init__(
        self,
        n_envs: int = 32,
        n_robots: int = 4,
        n_targets: int = 9,
        arena_radius: TensorLike = 5.0,
        sensor_range: TensorLike = 1.0,
        robot_max_speed: TensorLike = 0.1,
        target_max_speed: float = 0.075,
        p_turn: float = 0.05,
        n_sectors: int = 16,
        static_targets: bool = False,
        seed: int = 0,
        allow_fast_targets: bool = False,
        max_steps: int = 1000,
        device: Union[str, torch.device] = "cpu",
    ) -> None:
        if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        sim = CMOMMT(
            n_envs=n_envs,
            n_robots=n_robots,
            n_targets=n_targets,
            arena_radius=arena_radius,
            sensor_range=sensor_range,
            robot_max_speed=robot_max_speed,
            target_max_speed=target_max_speed,
            p_turn=p_turn,
            n_sectors=n_sectors,
            static_targets=static_targets,
            device=device,
            seed=seed,
            allow_fast_targets=allow_fast_targets,
        )
        super().__init__(device=sim.device, batch_size=torch.Size([sim.n_envs]))
        self.sim = sim
        self.max_steps = int(max_steps)
        self.steps = torch.zeros(sim.n_envs, dtype=torch.int64, device=self.device)
        self.group_map = {GROUP: [f"robot_{i}" for i in range(sim.n_robots)]}
        self._pending_seed: Optional[int] = None
        self._make_specs()

    @property
    def n_agents(self) -> int:
        """R, the robots of the group."""
        return self.sim.n_robots

    def _make_specs(self) -> None:
        E, R, M, D = self.sim.n_envs, self.sim.n_robots, self.sim.n_targets, self.sim.situation_dim
        device = self.device
        self.full_observation_spec = Composite(
            {
                GROUP: Composite(
                    {"observation": Bounded(0.0, 1.0, shape=(E, R, D), dtype=torch.float32, device=device)},
                    shape=(E, R),
                    device=device,
                ),
                "count": Bounded(0, M, shape=(E, 1), dtype=torch.int64, device=device),
                "observed_fraction": Bounded(0.0, 1.0, shape=(E, 1), dtype=torch.float32, device=device),
            },
            shape=(E,),
            device=device,
        )
        low = torch.tensor([-1.0, 0.0], device=device).expand(E, R, 2)
        self.full_action_spec = Composite(
            {
                GROUP: Composite(
                    {"action": Bounded(low, torch.ones_like(low), shape=(E, R, 2), dtype=torch.float32, device=device)},
                    shape=(E, R),
                    device=device,
                )
            },
            shape=(E,),
            device=device,
        )
        self.full_reward_spec = Composite(
            {
                GROUP: Composite(
                    {"reward": Bounded(-1.0, 1.0, shape=(E, R, 1), dtype=torch.float32, device=device)},
                    shape=(E, R),
                    device=device,
                )
            },
            shape=(E,),
            device=device,
        )
        self.full_done_spec = Composite(
            {
                key: Categorical(2, shape=(E, 1), dtype=torch.bool, device=device)
                for key in ("done", "terminated", "truncated")
            },
            shape=(E,),
            device=device,
        )

    # ------------------------------------------------------------------ EnvBase
    def _set_seed(self, seed: Optional[int]) -> None:
        # Applied at the next full reset: episode 0 of the new seed, as CMOMMT.reset(seed=seed).
        if seed is not None:
            self._pending_seed = int(seed)

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").to(self.device).reshape(self.sim.n_envs)
            if bool(mask.all()):
                mask = None
        if mask is not None:
            # A partial reset never applies a pending seed: TorchRL keeps the caller's entries of
            # the environments not selected, which a reseeding full reset would make stale.
            situations = self.sim.reset(mask=mask)
        elif self._pending_seed is not None:
            situations = self.sim.reset(seed=self._pending_seed)
            self._pending_seed = None
        else:
            situations = self.sim.reset()
        if mask is None:
            self.steps.zero_()
        else:
            self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        return self._output(situations, reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action"))
        result = self.sim.step(actions)
        self.steps = self.steps + 1
        return self._output(result.situations, reward=result.reward)

    def _output(self, situations: torch.Tensor, reward: Optional[torch.Tensor]) -> TensorDictBase:
        E, R = self.sim.n_envs, self.sim.n_robots
        truncated = (self.steps >= self.max_steps)[:, None]
        agents = {"observation": situations}
        if reward is not None:
            agents["reward"] = reward.to(torch.float32)[:, None, None].expand(E, R, 1).contiguous()
        return TensorDict(
            {
                GROUP: TensorDict(agents, batch_size=(E, R), device=self.device),
                "count": self.sim.count[:, None],
                "observed_fraction": observed_fraction(self.sim.observed)[:, None],
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated.clone(),
            },
            batch_size=(E,),
            device=self.device,
        )
