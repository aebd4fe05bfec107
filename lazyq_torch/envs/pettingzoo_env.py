"""PettingZoo ``ParallelEnv`` over one CMOMMT environment (docs/design.md §2).

Every robot is an agent (``"robot_0"`` .. ``"robot_{R-1}"``) that observes its own situation
(the two sensing rings, 2S components in [0, 1]), acts with a normalised ``(rotation / pi,
forward / max_speed)`` pair and receives the team reward ``sign(count_t - count_{t-1})`` (the
global reward given to every robot, as in the paper). Episodes never terminate; they are
truncated after ``max_steps`` steps. The batched simulator stays the engine: this wrapper runs it
with ``n_envs = 1`` and converts tensors to numpy at the boundary.
"""

from __future__ import annotations

from typing import Any, Optional, Union

import numpy as np
import torch

try:
    import gymnasium
    from pettingzoo import ParallelEnv
except ImportError as err:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "lazyq_torch.envs needs the optional dependencies PettingZoo and Gymnasium: pip install 'lazyq_torch[envs]'"
    ) from err

from lazyq_torch.sim import CMOMMT, observed_fraction

TensorLike = Union[float, int, torch.Tensor]


class CMOMMTParallelEnv(ParallelEnv):
    """CMOMMT as a PettingZoo parallel environment, one world, R robot agents.

    Observations are ``float32`` numpy arrays (2S,), the robot's situation, in
    ``Box(0, 1, (2S,))``; actions are ``Box(low=[-1, 0], high=[1, 1])`` (rotation / pi, forward /
    max speed; the simulator clips anything outside). Rewards are the team reward for every
    agent, terminations are always False, truncations become True for every agent at step
    ``max_steps`` (then ``agents`` is empty until the next ``reset``). Every agent's info holds
    the team ``count`` (int, observed targets) and ``observed_fraction`` (float in [0, 1]).

    Seeding: ``reset(seed=s)`` reseeds the simulator's counter-based generator, so the episode
    that follows is a function of ``s`` and the actions only; ``reset()`` without a seed starts
    the next episode of the current seed (the constructor's ``seed`` until a reset gives one).

    Args:
        n_robots: R, the agents.
        n_targets: M.
        arena_radius: the arena radius, as in :class:`lazyq_torch.sim.CMOMMT`.
        sensor_range: a float or a tensor (R,) (heterogeneous teams).
        robot_max_speed: a float or a tensor (R,).
        target_max_speed: the targets' speeds are uniform in [0, target_max_speed].
        p_turn: per-step probability that a target draws a new heading.
        n_sectors: S, sectors per sensing ring.
        static_targets: targets never move.
        device: device of the simulator's tensors.
        seed: seed of the counter-based generator.
        allow_fast_targets: allow targets faster than the slowest robot.
        max_steps: steps per episode before truncation.
        render_mode: None or ``"rgb_array"`` (``render()`` then returns an (H, W, 3) uint8 image).

    Attributes:
        sim: the underlying :class:`~lazyq_torch.sim.CMOMMT` with ``n_envs = 1``.

    Examples:
        >>> env = CMOMMTParallelEnv(n_robots=2, n_targets=3, max_steps=5)
        >>> observations, infos = env.reset(seed=0)
        >>> observations["robot_0"].shape, infos["robot_1"]["count"] >= 0
        ((32,), True)
        >>> actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        >>> observations, rewards, terminations, truncations, infos = env.step(actions)
        >>> rewards["robot_0"] == rewards["robot_1"]
        True
    """

    metadata = {"name": "cmommt_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        n_robots: int = 4,
        n_targets: int = 9,
        arena_radius: TensorLike = 5.0,
        sensor_range: TensorLike = 1.0,
        robot_max_speed: TensorLike = 0.1,
        target_max_speed: float = 0.075,
        p_turn: float = 0.05,
        n_sectors: int = 16,
        static_targets: bool = False,
        device: Union[str, torch.device] = "cpu",
        seed: int = 0,
        allow_fast_targets: bool = False,
        max_steps: int = 1000,
        render_mode: Optional[str] = None,
    ) -> None:
        if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.sim = CMOMMT(
            n_envs=1,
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
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.possible_agents = [f"robot_{i}" for i in range(self.sim.n_robots)]
        self.agents: list[str] = []
        self._agent_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        dim = self.sim.situation_dim
        # One object per agent, returned by every call (PettingZoo's API test checks identity,
        # and seeding a space only works if it is not a fresh copy).
        self.observation_spaces = {
            agent: gymnasium.spaces.Box(0.0, 1.0, (dim,), np.float32) for agent in self.possible_agents
        }
        self.action_spaces = {
            agent: gymnasium.spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 1.0], np.float32))
            for agent in self.possible_agents
        }
        self.t = 0

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """``Box(0, 1, (2S,), float32)``, the same object for every call."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """``Box([-1, 0], [1, 1], float32)``, the same object for every call."""
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ episode
    def reset(
        self, seed: Optional[int] = None, options: Optional[dict] = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode (``options`` is accepted and unused).

        Returns:
            observations {agent: (2S,) float32}, infos {agent: {"count", "observed_fraction"}}.
        """
        situations = self.sim.reset(seed=seed)
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._observations(situations), self._infos()

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]:
        """Advance the world one step with every live agent's action.

        Args:
            actions: {agent: array-like (2,)} for exactly the agents in ``self.agents``.

        Returns:
            observations, rewards (the team reward, float, for every agent), terminations (all
            False), truncations (all True at step ``max_steps``), infos.

        Raises:
            RuntimeError: the episode is over (or never started): call ``reset``.
            ValueError: missing or unknown agents, or an action of the wrong shape.
        """
        if not self.agents:
            raise RuntimeError("no live agents: call reset() before step() (the episode is over or not started)")
        missing = [agent for agent in self.agents if agent not in actions]
        unknown = [agent for agent in actions if agent not in self._agent_index]
        if missing or unknown:
            raise ValueError(f"actions must have one entry per live agent; missing {missing}, unknown {unknown}")
        rows = []
        for agent in self.agents:
            action = np.asarray(actions[agent], dtype=np.float32)
            if action.shape != (2,):
                raise ValueError(f"action of {agent} must have shape (2,), got {action.shape}")
            rows.append(action)
        result = self.sim.step(torch.from_numpy(np.stack(rows))[None].to(self.sim.device))
        self.t += 1

        agents = self.agents
        reward = float(result.reward[0])
        truncated = self.t >= self.max_steps
        observations = self._observations(result.situations)
        rewards = {agent: reward for agent in agents}
        terminations = {agent: False for agent in agents}
        truncations = {agent: truncated for agent in agents}
        infos = self._infos()
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _observations(self, situations: torch.Tensor) -> dict[str, np.ndarray]:
        array = situations[0].detach().to("cpu", torch.float32).numpy()
        return {agent: array[self._agent_index[agent]].copy() for agent in self.agents}

    def _infos(self) -> dict[str, dict]:
        count = int(self.sim.count[0])
        fraction = float(observed_fraction(self.sim.observed)[0])
        return {agent: {"count": count, "observed_fraction": fraction} for agent in self.agents}

    # ------------------------------------------------------------------ rendering
    def render(self) -> Optional[np.ndarray]:
        """The arena as an (H, W, 3) uint8 image when ``render_mode="rgb_array"``, else None (with a warning).

        Robots are blue dots with a heading tick and their sensor disk; targets are red when
        observed and grey otherwise.
        """
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        sim = self.sim
        radius = float(sim.arena_radius[0])
        robot_pos = sim.robot_pos[0].detach().cpu().numpy()
        heading = sim.robot_heading[0].detach().cpu().numpy()
        sensor_range = sim.sensor_range.detach().cpu().numpy()
        target_pos = sim.target_pos[0].detach().cpu().numpy()
        observed = sim.observed[0].detach().cpu().numpy()

        # Figure + Agg canvas directly, not pyplot: no global backend state, no GUI.
        figure = Figure(figsize=(4, 4), dpi=80)
        canvas = FigureCanvasAgg(figure)
        axes = figure.add_axes((0, 0, 1, 1))
        axes.set_xlim(-1.05 * radius, 1.05 * radius)
        axes.set_ylim(-1.05 * radius, 1.05 * radius)
        axes.set_aspect("equal")
        axes.axis("off")
        axes.add_patch(Circle((0.0, 0.0), radius, fill=False, color="black", linewidth=1.5))
        for (x, y), reach in zip(robot_pos, sensor_range):
            axes.add_patch(Circle((x, y), reach, color="tab:blue", alpha=0.12, linewidth=0))
        tick = 0.5 * float(sensor_range.min())
        axes.plot(
            np.stack((robot_pos[:, 0], robot_pos[:, 0] + tick * np.cos(heading))),
            np.stack((robot_pos[:, 1], robot_pos[:, 1] + tick * np.sin(heading))),
            color="tab:blue",
            linewidth=1.5,
        )
        axes.scatter(robot_pos[:, 0], robot_pos[:, 1], s=30, color="tab:blue", zorder=3)
        if target_pos.shape[0]:
            colors = np.where(observed, "tab:red", "tab:gray")
            axes.scatter(target_pos[:, 0], target_pos[:, 1], s=20, c=colors, marker="x", zorder=3)
        axes.text(-radius, radius, f"t={self.t} count={int(sim.count[0])}", fontsize=8, verticalalignment="top")
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Nothing to release (render builds a new figure each call)."""


def parallel_env(**kwargs: Any) -> CMOMMTParallelEnv:
    """PettingZoo-style constructor: ``parallel_env(**kwargs)`` is ``CMOMMTParallelEnv(**kwargs)``."""
    return CMOMMTParallelEnv(**kwargs)
