"""Model-Free Episodic Control (Blundell et al. 2016) on Gymnasium ``CartPole-v1``.

A second learner built on the lazy-Q building blocks, to show that they stand alone: this file
imports only :mod:`lazyq_torch.matchers` and :mod:`lazyq_torch.aggregators` from our package
(``tests/test_mfec_example.py`` checks it).

MFEC keeps, for every discrete action ``a``, an episodic memory of (state embedding, return)
pairs. The value of ``(s, a)`` is the stored return when ``s`` itself is in ``a``'s memory,
otherwise the aggregate (``"mean"`` in MFEC; ``"min"``/``"max"`` for ablation, or NEC's
distance-weighted ``"inverse_distance"``) of the returns of the k nearest stored embeddings (L1
here, found by a matcher; k = 11 as in the paper).
Actions are epsilon-greedy, epsilon decaying from 1 to 0.01 over the first 10 episodes (a
warm-up that the paper, on long Atari episodes, did not need; see :func:`train`).
At the end of an episode every visited ``(s_t, a_t)`` is written with its discounted return
``R_t = sum_i gamma^i r_{t+i}``: an exact match keeps the larger return (MFEC's max update),
anything else is appended, and beyond ``capacity`` the new entries overwrite the oldest ones in
place (``matcher.replace``: a capacity-bounded memory, the index is never rebuilt). (States near
the end of an episode truncated at 500 steps get low returns although they did not fail; MFEC
does not bootstrap, and neither does this example.)

The embedding is the CartPole state divided by fixed per-component scales (so L1 weighs the four
components comparably) or, with ``projection_dim``, a fixed Gaussian random projection of it
(MFEC's embedding for pixels; for a 4-d state it only shows the option).

Run::

    python examples/mfec_cartpole.py --episodes 100 --seed 0
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from lazyq_torch.aggregators import Aggregator
from lazyq_torch.matchers import make_matcher

CARTPOLE_SCALE = (2.4, 3.0, 0.2095, 3.5)
"""Per-component scales of the CartPole state (cart position and pole angle at their
termination bounds, velocities at a typical magnitude), so that L1 weighs them comparably."""


class ActionMemory:
    """One action's episodic memory: keys (N, D) float32 and returns (N,) float32, N <= capacity.

    Row i of ``keys`` is the matcher's id i. Until the memory is full, new entries are appended;
    then each new entry overwrites the oldest one's row (a ring: ``next_slot`` is the oldest row),
    by ``matcher.replace``, so the index is updated in place instead of rebuilt.

    Args:
        dim: D, the embedding dimension.
        capacity: the most entries kept; beyond it the oldest are overwritten.
        matcher: name for :func:`lazyq_torch.matchers.make_matcher`.
        matcher_kwargs: its constructor arguments.
    """

    def __init__(self, dim: int, capacity: int, matcher: str, matcher_kwargs: dict) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self.keys = torch.empty(0, dim)
        self.returns = torch.empty(0)
        self.next_slot = 0  # once full: the row of the oldest entry, overwritten next
        self.matcher = make_matcher(matcher, **matcher_kwargs)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def estimate(self, key: Tensor, k: int, aggregator: Aggregator) -> float:
        """Q(s, a) of one embedding ``key`` (1, D); ``+inf`` while the memory is empty.

        The empty-memory value makes the greedy policy try every action once (a choice: MFEC
        does not say what an empty memory is worth).
        """
        if len(self) == 0:
            return math.inf
        distances, indices = self.matcher.search(key, k)
        if distances[0, 0] == 0.0:  # the state itself is stored: its return, as in MFEC
            return float(self.returns[indices[0, 0]])
        valid = indices >= 0
        # The distances matter to a weighting aggregator ("inverse_distance"); the others ignore them.
        return float(aggregator(self.returns[indices.clamp(min=0)], valid, distances)[0])

    def write(self, keys: Tensor, returns: Tensor) -> None:
        """Write one episode's embeddings (T, D) and discounted returns (T,).

        A key already stored keeps the larger return; new keys (deduplicated, keeping their
        largest return) are appended while there is room (the index is extended with them) and
        then overwrite the oldest entries in place (``matcher.replace``; ids are rows, so the
        replaced rows keep their ids).
        """
        if len(self):
            distances, indices = self.matcher.search(keys, 1)
            hit = distances[:, 0] == 0.0
            if hit.any():
                self.returns.scatter_reduce_(0, indices[hit, 0], returns[hit], reduce="amax")
            keys, returns = keys[~hit], returns[~hit]
        if keys.shape[0] == 0:
            return
        keys, inverse = torch.unique(keys, dim=0, return_inverse=True)
        returns = torch.full((keys.shape[0],), -math.inf).scatter_reduce_(0, inverse, returns, reduce="amax")
        keys, returns = keys[-self.capacity :], returns[-self.capacity :]  # more than fit: the last ones
        room = self.capacity - len(self)
        if room > 0:
            self.keys = torch.cat((self.keys, keys[:room]))
            self.returns = torch.cat((self.returns, returns[:room]))
            self.matcher.add(keys[:room])
            keys, returns = keys[room:], returns[room:]
        if keys.shape[0]:
            slots = (self.next_slot + torch.arange(keys.shape[0])) % self.capacity
            self.keys[slots] = keys
            self.returns[slots] = returns
            self.matcher.replace(slots, keys)
            self.next_slot = int(slots[-1] + 1) % self.capacity


def discounted_returns(rewards: Sequence[float], gamma: float) -> Tensor:
    """``R_t = sum_i gamma^i r_{t+i}`` for t = 0..T-1, as a (T,) float32 tensor."""
    returns = np.empty(len(rewards), dtype=np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        returns[t] = running
    return torch.from_numpy(returns.astype(np.float32))


def train(
    n_episodes: int,
    seed: int = 0,
    k: int = 11,
    matcher: str = "cdist",
    aggregator: str = "mean",
    epsilon: float = 0.01,
    epsilon_start: float = 1.0,
    exploration_episodes: int = 10,
    gamma: float = 0.99,
    capacity: int = 5_000,
    projection_dim: int | None = None,
    matcher_kwargs: dict | None = None,
) -> list[float]:
    """Train MFEC on ``CartPole-v1`` and return the (undiscounted) return of every episode.

    Args:
        n_episodes: episodes to run.
        seed: seeds the environment, the action sampler, epsilon, the projection and the matchers.
        k: neighbours whose returns are aggregated.
        matcher: matcher name (``"cdist"``, ``"kernel"``, ``"faiss_flat"``, ``"auto"``: the ones
            that can replace keys).
        aggregator: ``"mean"`` (MFEC), ``"min"``, ``"max"`` or ``"inverse_distance"`` (NEC's
            ``1 / (d + delta)`` weights).
        epsilon: probability of a uniformly random action once exploration is over.
        epsilon_start: that probability in the first episode; it decays linearly to
            ``epsilon`` over ``exploration_episodes`` episodes. Without this warm-up a greedy
            MFEC can lock onto one action: if the first short episode happens to use mostly
            one action, that action's nearby returns beat the other's few far ones forever
            (seen on 1 seed of 8 with a fixed epsilon of 0.01 or 0.05).
        exploration_episodes: episodes of the linear decay (0: ``epsilon`` from the start).
        gamma: discount of the stored returns.
        capacity: entries kept per action (then the oldest are overwritten in place).
        projection_dim: None for the scaled state as embedding, or the output dimension of a
            fixed Gaussian random projection of it.
        matcher_kwargs: matcher constructor arguments; default one thread (tiny per-step
            searches stall with two, docs/design.md §8) and the seed.

    Returns:
        list of ``n_episodes`` episode returns (steps balanced, at most 500).
    """
    env = gym.make("CartPole-v1")
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    n_actions = int(env.action_space.n)
    scale = torch.tensor(CARTPOLE_SCALE)
    state_dim = scale.shape[0]
    if projection_dim is None:
        projection = torch.diag(1.0 / scale)
    else:
        generator = torch.Generator().manual_seed(seed)
        gaussian = torch.randn(state_dim, projection_dim, generator=generator) / math.sqrt(projection_dim)
        projection = torch.diag(1.0 / scale) @ gaussian
    kwargs = {"n_threads": 1, "seed": seed} if matcher_kwargs is None else dict(matcher_kwargs)
    memories = [ActionMemory(projection.shape[1], capacity, matcher, kwargs) for _ in range(n_actions)]
    reduce = Aggregator(aggregator)

    episode_returns: list[float] = []
    for episode in range(n_episodes):
        state, _ = env.reset(seed=seed if episode == 0 else None)
        progress = min(1.0, episode / exploration_episodes) if exploration_episodes > 0 else 1.0
        episode_epsilon = epsilon_start + (epsilon - epsilon_start) * progress
        keys, actions, rewards = [], [], []
        done = False
        while not done:
            key = torch.from_numpy(np.asarray(state, dtype=np.float32))[None, :] @ projection
            if rng.random() < episode_epsilon:
                action = int(env.action_space.sample())
            else:
                values = np.array([memory.estimate(key, k, reduce) for memory in memories])
                best = np.flatnonzero(values == values.max())
                action = int(best[0] if best.size == 1 else rng.choice(best))
            state, reward, terminated, truncated, _ = env.step(action)
            keys.append(key)
            actions.append(action)
            rewards.append(float(reward))
            done = terminated or truncated
        returns = discounted_returns(rewards, gamma)
        keys_t, actions_t = torch.cat(keys), torch.tensor(actions)
        for action, memory in enumerate(memories):
            chosen = actions_t == action
            if chosen.any():
                memory.write(keys_t[chosen], returns[chosen])
        episode_returns.append(float(sum(rewards)))
    env.close()
    return episode_returns


def random_returns(n_episodes: int, seed: int = 0) -> list[float]:
    """Returns of ``n_episodes`` episodes of the uniformly random policy on ``CartPole-v1``."""
    env = gym.make("CartPole-v1")
    env.action_space.seed(seed)
    episode_returns = []
    for episode in range(n_episodes):
        env.reset(seed=seed if episode == 0 else None)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        episode_returns.append(total)
    env.close()
    return episode_returns


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--last", type=int, default=50, help="episodes averaged at the end")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k", type=int, default=11)
    parser.add_argument("--matcher", default="cdist")
    parser.add_argument("--aggregator", default="mean", choices=("min", "mean", "max", "inverse_distance"))
    args = parser.parse_args(argv)
    learned = train(args.episodes, args.seed, k=args.k, matcher=args.matcher, aggregator=args.aggregator)
    baseline = random_returns(args.episodes, args.seed)
    last, random_last = np.array(learned[-args.last :]), np.array(baseline[-args.last :])
    print(
        f"MFEC ({args.matcher}, {args.aggregator}, k={args.k}): mean return of the last {args.last} of "
        f"{args.episodes} episodes {last.mean():.1f} +- {last.std(ddof=1) / math.sqrt(last.size):.1f} (s.e.); "
        f"random policy {random_last.mean():.1f} +- {random_last.std(ddof=1) / math.sqrt(random_last.size):.1f}"
    )


if __name__ == "__main__":
    main()
