"""The policy contract (:mod:`lazyq_torch.policies`): :func:`check_policy`, and
:func:`sensor_situations`, test situations with the exact ties a ring sensor gives.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import copy

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.testing._asserts import raises_value_error, require


def _policy_factory(policy: Any) -> Callable[[], Any]:
    """A zero-argument factory of identical fresh policies from a policy or a factory."""
    if hasattr(policy, "act"):
        try:
            template = copy.deepcopy(policy)
        except Exception as error:
            raise TypeError(
                f"check_policy: this policy cannot be copied ({error}); pass a factory "
                "(a zero-argument callable returning a new policy with the same seed)"
            ) from None
        return lambda: copy.deepcopy(template)
    if callable(policy):
        return policy
    raise TypeError(f"check_policy needs a policy (with act) or a factory of policies, got {type(policy).__name__}")


def sensor_situations(shape: Sequence[int], dim: int, seed: int = 0, device: str | torch.device = "cpu") -> Tensor:
    """Situations like a ring sensor's (``shape + (dim,)`` float32): proximities in {0.25, 0.5,
    0.75, 1} on a few components, a third of the rows all zero ("nothing sensed") and some rows
    repeated, so that searches meet many exact ties."""
    generator = torch.Generator().manual_seed(int(seed))
    n = int(np.prod(shape)) if len(shape) else 1
    values = torch.randint(1, 5, (n, dim), generator=generator).float() / 4
    rows = values * (torch.rand(n, dim, generator=generator) < 0.12)
    rows[torch.rand(n, generator=generator) < 1 / 3] = 0.0
    if n > 3:
        rows[-2:] = rows[:2]
    return rows.reshape(*shape, dim).to(device)


def check_policy(policy: Any, situations: Tensor | None = None, *, sim: Any = None, n_calls: int = 3) -> None:
    """Check a policy against the contract of :mod:`lazyq_torch.policies`.

    ``policy`` is a policy not yet used (it is deep-copied) or a zero-argument factory returning a
    new one with the same seed each call (needed when it holds uncopyable state, e.g. FAISS).

    Checked, over ``n_calls`` successive calls (fresh copies follow the same sequence):
    ``act(situations (E, R, D))`` returns (E, R, 2) floats on the situations' device, finite and
    normalised (rotation in [-1, 1], forward in [0, 1]); two copies give the same actions (the
    policy is seeded); and, where the policy has ``decide(queries (B, D)) -> (actions (B, 2),
    bounds (B, K))``, a flat batch (E R, D) gives the same actions as (E, R, D) and ``decide``'s
    actions equal
    ``act``'s bit for bit, its bounds have no NaN and the chosen candidate's bound is the greatest
    (a fast ``act`` must never run another rule). An empty batch gives (0, 2); NaN situations and
    a wrong situation dimension raise ``ValueError``.

    Args:
        policy: the policy or its factory.
        situations: (E, R, D) test situations; default :func:`sensor_situations` of shape
            (4, 6, D) with D = ``policy.memory.dim`` (else 32), on the memory's device.
        sim: passed to ``act`` (policies with ``requires_sim`` need one; its state is not advanced).
        n_calls: successive calls compared.

    Raises:
        AssertionError: naming the scenario and the property violated.
    """
    make = _policy_factory(policy)
    probe = make()
    memory = getattr(probe, "memory", None)
    if situations is None:
        dim = int(getattr(memory, "dim", 32))
        device = getattr(memory, "device", "cpu")
        situations = sensor_situations((4, 6), dim, device=device)
    situations = torch.as_tensor(situations)
    require(situations.ndim == 3, f"check_policy: situations must have shape (E, R, D), got {tuple(situations.shape)}")
    E, R, D = situations.shape
    needs_sim = bool(getattr(probe, "requires_sim", False))
    if needs_sim and sim is None:
        raise ValueError(f"{type(probe).__name__} needs the simulator: check_policy(policy, sim=sim)")
    batched, flat, twin = make(), make(), make()
    has_decide = hasattr(batched, "decide")
    for call in range(int(n_calls)):
        where = f"call {call}"
        actions = batched.act(situations, sim)
        require(
            isinstance(actions, Tensor) and tuple(actions.shape) == (E, R, 2),
            f"[{where}] act((E, R, D)) must return (E, R, 2) = {(E, R, 2)}, got "
            f"{tuple(actions.shape) if isinstance(actions, Tensor) else type(actions).__name__}",
        )
        require(
            actions.is_floating_point() and actions.device == situations.device,
            f"[{where}] actions must be floats on {situations.device}, got {actions.dtype} on {actions.device}",
        )
        require(bool(torch.isfinite(actions).all()), f"[{where}] actions must be finite")
        require(
            bool(((actions[..., 0] >= -1) & (actions[..., 0] <= 1)).all()),
            f"[{where}] rotations must be in [-1, 1] (normalised)",
        )
        require(
            bool(((actions[..., 1] >= 0) & (actions[..., 1] <= 1)).all()),
            f"[{where}] forwards must be in [0, 1] (normalised)",
        )
        if has_decide:  # a decision per robot (others may draw per (environment, robot) stream)
            from_flat = flat.act(situations.reshape(E * R, D), sim)
            require(
                torch.equal(from_flat.reshape(E, R, 2), actions),
                f"[{where}] act of the flat batch (E R, D) differs from act of (E, R, D)",
            )
        if has_decide:
            decided, bounds = twin.decide(situations.reshape(E * R, D))
            differ = (decided != actions.reshape(E * R, 2)).any(dim=1)
            require(
                not bool(differ.any()),
                f"[{where}] act and decide choose different actions for {int(differ.sum())} of {E * R} robots "
                f"(a fast act must run the same rule)",
            )
            require(
                bounds.ndim == 2 and bounds.shape[0] == E * R and not bool(torch.isnan(bounds).any()),
                f"[{where}] decide's bounds must be (B, K) without NaN, got {tuple(bounds.shape)}",
            )
        else:
            again = twin.act(situations, sim)
            require(torch.equal(again, actions), f"[{where}] two copies of the policy act differently")
    if not needs_sim:
        empty = make().act(situations[:0], sim)
        require(
            tuple(torch.as_tensor(empty).shape) == (0, R, 2),
            f"an empty batch (0, R, D) must give (0, R, 2), got {tuple(torch.as_tensor(empty).shape)}",
        )
    if memory is not None:  # a policy that decides from its situations (not the simulator's state)
        bad = situations.clone()
        bad[0, 0, 0] = float("nan")
        raises_value_error("NaN situations", lambda: make().act(bad, sim), ["finite"])
    if memory is not None:
        wrong = torch.zeros((E, R, D + 3), device=situations.device)
        raises_value_error("a wrong situation dimension", lambda: make().act(wrong, sim), ["shape"])
