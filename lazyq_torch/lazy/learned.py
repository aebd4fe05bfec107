"""A situation embedding learned from the lazy memory alone (beyond the paper, docs/beyond.md).

The paper compares situations by L1 over the raw sensor rings. Here a small map
``phi: (..., D) -> (..., d)`` is fitted to the memory's own tensors (situations, actions, next
situations, team rewards and counts: what the paper's learner sees; never the simulator), and
the matchers then search ``phi(s)`` and the keys ``[phi(s), w a]`` instead of the raw situations.
It is a situation transform of the one rule (:mod:`lazyq_torch.lazy.rule`): memory and queries
go through the same ``phi`` before any matching, so every matcher and backend works on it
unchanged (the embedding is a float32 tensor of dimension d).

:class:`LearnedEmbedding` is the configuration (``conf/policy/lazy_learned*.yaml``); its
:meth:`~LearnedEmbedding.fit` trains on a memory and returns a :class:`FittedEmbedding`.

Models (``embedding``):

* ``"linear"``: ``phi(s) = s W`` (D x d); with d = D it starts at the identity (the raw metric),
  else at a seeded random projection;
* ``"mlp"``: one hidden layer, ``phi(s) = tanh(s W1 + b1) W2``;
* ``"ring"``: a learned circular convolution of each sensor ring (S weights per ring, the same at
  every bearing, d = D), started at the identity: the ring blur of ``ring_smoothing`` with a
  kernel fitted to the memory instead of a Gaussian (``n_sectors`` from the memory's metadata,
  else 16).

Objectives (``objective``), all computed from memory tensors:

* ``"count"``: nearness predicts the team count after the step. Metric learning for kernel
  regression (Weinberger and Tesauro 2007) with the L1 distance the matchers use: each entry's
  count is predicted by the softmax over ``-|phi(s_i) - phi(s_j)|_1 / (bandwidth * mean)`` of
  the other entries' counts (leave one out), and the squared error is minimised.
* ``"utility"``: the same over the key space the similar sets search,
  ``|phi(s_i) - phi(s_j)|_1 + w |a_i - a_j|_1``, predicting the sign utility (the team reward
  that followed a_j): nearness of keys predicts the next-step reward.
* ``"transition"``: phi is the bottleneck of a forward model ``(phi(s_j), a_j) -> (s'_j, count_j)``
  (an MLP decoder, squared error): the part of a situation that predicts what an action leads to.
* ``"inverse"``: an inverse model ``(phi(s_j), phi(s'_j)) -> a_j`` (an MLP decoder, squared
  error; Pathak et al. 2017): the part of a situation that the robot's own action changes.
* ``"bisimulation"``: ``|phi(s_i) - phi(s_j)|_1`` is fitted to
  ``|c_i - c_j| + discount |phi(s'_i) - phi(s'_j)|_1`` (target held fixed per step) over random
  pairs: an L1 bisimulation-style metric (Zhang et al. 2021, "Deep bisimulation for control")
  on the count.

Input components that never vary in the memory (e.g. the robots ring of a single-robot memory)
are masked out: the memory says nothing about them, so they must not move the embedding of a
test situation. After training the embedding is rescaled so that the mean L1 distance between
memory situations equals the raw one (``scale="input"``; the action weight keeps its meaning) or
kept as trained (``scale="learned"``), and rounded to multiples of :data:`QUANTUM` (exact L1 sums:
every backend finds the same distances). Training is full-batch or seeded minibatch Adam on the
memory's device, seeded by ``seed``: the same memory gives the same embedding.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections import OrderedDict
from typing import Optional

import torch
from torch import Tensor

from lazyq_torch.memory import LazyMemory
from lazyq_torch.native import torch_threads

EMBEDDINGS = ("linear", "mlp", "ring")
OBJECTIVES = ("count", "utility", "transition", "inverse", "bisimulation")
SCALES = ("input", "learned")

QUANTUM = 2.0**-12
"""The embedding's output grid: components are multiples of 2^-12, so every L1 sum of an
embedding below 4096 is exact in float32 and the torch and compiled backends, which add in
different orders, find the same distances (bit-for-bit equal decisions)."""

_FITTED: "OrderedDict[tuple, FittedEmbedding]" = OrderedDict()
_FITTED_MAX = 16
"""Embeddings already trained in this process, by (spec, action weight, memory digest): training
is deterministic, so a second policy over the same memory (every team size of a Fig. 11 sweep)
gets the same embedding without training again."""


def memory_digest(memory: LazyMemory) -> str:
    """sha256 of the memory tensors an embedding is learned from (its identity for the cache)."""
    digest = hashlib.sha256()
    for tensor in (memory.situations, memory.actions, memory.next_situations, memory.utilities, memory.counts):
        if tensor is None:
            digest.update(b"none")
            continue
        tensor = tensor.detach().to("cpu").contiguous()
        digest.update(str((tuple(tensor.shape), tensor.dtype)).encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def _integer(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _number(
    name: str, value, low: float, high: float | None = None, low_open: bool = False, high_open: bool = False
) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value == value
    if ok:
        ok = (value > low if low_open else value >= low) and (
            high is None or (value < high if high_open else value <= high)
        )
    if not ok:
        left, right = "(" if low_open else "[", ")" if high_open or high is None else "]"
        raise ValueError(
            f"{name} must be a number in {left}{low:g}, {'inf' if high is None else f'{high:g}'}{right}, got {value!r}"
        )
    return float(value)


class FittedEmbedding:
    """A trained situation embedding: ``(..., D) float -> (..., d) float32``, on any device.

    Attributes:
        input_dim: D; ``dim``: d; ``spec``: the :class:`LearnedEmbedding` that trained it;
        ``loss``: (steps,) the training losses (for inspection).
    """

    def __init__(
        self, spec: "LearnedEmbedding", mask: Tensor, weights: dict[str, Tensor], scale: float, loss: Tensor
    ) -> None:
        self.spec = spec
        self.mask = mask.detach().to(torch.float32)
        if spec.embedding == "ring":  # applied as its (D, D) map
            weights = {"out": _circulant(weights["kernels"].detach())}
        self.kind = "mlp" if spec.embedding == "mlp" else "linear"
        self.weights = {name: w.detach().to(torch.float32).contiguous() for name, w in weights.items()}
        self.scale = float(scale)
        self.loss = loss.detach().cpu()
        self.input_dim = int(mask.shape[0])
        self.dim = int(self.weights["out"].shape[1])

    def to(self, device) -> "FittedEmbedding":
        """The same embedding with its tensors on ``device`` (a no-op when already there)."""
        device = torch.device(device)
        if self.mask.device == device:
            return self
        moved = object.__new__(FittedEmbedding)
        moved.__dict__.update(self.__dict__)
        moved.mask = self.mask.to(device)
        moved.weights = {name: w.to(device) for name, w in self.weights.items()}
        return moved

    def __call__(self, situations: Tensor) -> Tensor:
        """Args: situations (..., D). Returns: (..., d) float32 on the situations' device."""
        if situations.shape[-1] != self.input_dim:
            raise ValueError(f"situations must have shape (..., {self.input_dim}), got {tuple(situations.shape)}")
        embedding = self.to(situations.device)
        with torch.no_grad():
            out = _forward(embedding.kind, embedding.weights, situations.to(torch.float32) * embedding.mask)
        return (torch.round(out * (self.scale / QUANTUM)) * QUANTUM).contiguous()

    def __repr__(self) -> str:
        return f"FittedEmbedding({self.spec.embedding}, {self.spec.objective}, D={self.input_dim} -> d={self.dim})"


def _circulant(kernels: Tensor) -> Tensor:
    """The (D, D) block-diagonal map of per-ring circular convolutions, ``kernels`` (n_rings, S):
    output sector i of ring r sums input sector j times ``kernels[r, (i - j) mod S]``."""
    n_rings, S = kernels.shape
    i = torch.arange(S, device=kernels.device)
    index = (i[None, :] - i[:, None]) % S  # [j, i]
    return torch.block_diag(*(kernels[r][index] for r in range(n_rings)))


def _forward(embedding: str, weights: dict[str, Tensor], inputs: Tensor) -> Tensor:
    if embedding == "ring":
        return inputs @ _circulant(weights["kernels"])
    if embedding == "linear":
        return inputs @ weights["out"]
    return torch.tanh(inputs @ weights["hidden"] + weights["hidden_bias"]) @ weights["out"]


def _pairwise_l1(a: Tensor, b: Tensor) -> Tensor:
    """(n, m) L1 distances of rows, differentiable (torch.cdist with p = 1 has a backward)."""
    return torch.cdist(a, b, p=1.0)


def _mean_pairwise_l1(x: Tensor, generator: torch.Generator, n_pairs: int = 4096) -> Tensor:
    n = x.shape[0]
    i = torch.randint(0, n, (n_pairs,), generator=generator).to(x.device)
    j = torch.randint(0, n, (n_pairs,), generator=generator).to(x.device)
    return (x[i] - x[j]).abs().sum(-1).mean()


@dataclasses.dataclass(frozen=True)
class LearnedEmbedding:
    """How to learn a situation embedding from a memory (a situation transform of the lazy rule).

    Args:
        embedding: ``"linear"`` or ``"mlp"``.
        objective: ``"count"``, ``"utility"``, ``"transition"`` or ``"bisimulation"`` (module docstring).
        embedding_dim: d >= 1; None: d = D (the linear map then starts at the identity).
        hidden_dim: width of the mlp's hidden layer (and of the transition decoder).
        train_steps: Adam steps (>= 1).
        learning_rate: Adam's step size (> 0).
        weight_decay: L2 penalty on the weights (>= 0).
        batch_size: entries per step (the queries of the kernel objectives); the whole memory
            when it is smaller.
        max_train_entries: a larger memory is subsampled (seeded) to this many entries for training.
        discount: of the bisimulation objective, in [0, 1).
        bandwidth: of the kernel objectives (> 0): the softmax weights ``exp(-dist / (bandwidth *
            mean dist))``, so they depend on the metric's shape, not its scale.
        scale: ``"input"`` (mean L1 distance of the memory's situations kept) or ``"learned"``.
        seed: seed of the initial weights and of the minibatches.

    >>> spec = LearnedEmbedding(objective="count", embedding_dim=4, train_steps=5)
    >>> spec.embedding, spec.embedding_dim
    ('linear', 4)
    """

    embedding: str = "linear"
    objective: str = "count"
    embedding_dim: Optional[int] = None
    hidden_dim: int = 64
    train_steps: int = 300
    learning_rate: float = 0.01
    weight_decay: float = 0.0
    batch_size: int = 256
    max_train_entries: int = 4000
    discount: float = 0.5
    bandwidth: float = 1.0
    scale: str = "input"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.embedding not in EMBEDDINGS:
            raise ValueError(f"embedding must be one of {EMBEDDINGS}, got {self.embedding!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.scale not in SCALES:
            raise ValueError(f"scale must be one of {SCALES}, got {self.scale!r}")
        if self.embedding_dim is not None:
            _integer("embedding_dim", self.embedding_dim, 1)
        _integer("hidden_dim", self.hidden_dim, 1)
        _integer("train_steps", self.train_steps, 1)
        _integer("batch_size", self.batch_size, 1)
        _integer("max_train_entries", self.max_train_entries, 2)
        _integer("seed", self.seed, 0)
        _number("learning_rate", self.learning_rate, 0.0, low_open=True)
        _number("weight_decay", self.weight_decay, 0.0)
        _number("discount", self.discount, 0.0, 1.0, high_open=True)
        _number("bandwidth", self.bandwidth, 0.0, low_open=True)

    # ------------------------------------------------------------------ training
    def fit(self, memory: LazyMemory, action_weight: float = 1.0) -> FittedEmbedding:
        """Train the embedding on ``memory`` (its tensors only) and return it.

        Args:
            memory: N >= 2 entries of dimension D (counts needed by ``count``, ``transition``
                and ``bisimulation``).
            action_weight: w of the key space (the ``utility`` objective's distance).

        Returns:
            a :class:`FittedEmbedding` ``(..., D) -> (..., d)`` on the memory's device.
        """
        if len(memory) < 2:
            raise ValueError("a learned embedding needs a memory of at least 2 entries")
        if self.objective not in ("utility", "inverse") and memory.counts is None:
            raise ValueError(f"objective={self.objective!r} needs a memory with counts")
        key = (self, float(action_weight), str(memory.device), memory_digest(memory))
        fitted = _FITTED.get(key)
        if fitted is None:
            fitted = self._fit(memory, float(action_weight))
            _FITTED[key] = fitted
            while len(_FITTED) > _FITTED_MAX:
                _FITTED.popitem(last=False)
        return fitted

    def _fit(self, memory: LazyMemory, action_weight: float) -> FittedEmbedding:
        # One torch thread on CPU: the same weights whatever the caller's setting (torch's CPU
        # reductions split by thread count), those of the app's runs (n_threads: 1), and no stall
        # of these small ops when another process holds a core (docs/design.md §8).
        with torch_threads(1 if memory.device.type == "cpu" else None):
            return self._fit_here(memory, action_weight)

    def _fit_here(self, memory: LazyMemory, action_weight: float) -> FittedEmbedding:
        device = memory.device
        generator = torch.Generator().manual_seed(int(self.seed))
        n = len(memory)
        if n > self.max_train_entries:
            memory = memory[torch.randperm(n, generator=generator)[: self.max_train_entries].to(device)]
        situations, next_situations = memory.situations, memory.next_situations
        D = situations.shape[1]
        d = D if self.embedding_dim is None else int(self.embedding_dim)
        n_sectors = int(memory.n_sectors or 16)
        if self.embedding == "ring" and (D % n_sectors or d != D):
            raise ValueError(
                f"embedding='ring' needs embedding_dim null and a situation dimension D={D} that is a "
                f"multiple of the ring's {n_sectors} sectors"
            )
        varies = torch.cat((situations, next_situations)).amax(0) > torch.cat((situations, next_situations)).amin(0)
        mask = varies.to(torch.float32)
        inputs, next_inputs = situations * mask, next_situations * mask
        weights = self._initial_weights(D, d, device, generator, n_sectors)
        head = self._head(d, D, device, generator)
        parameters = [*weights.values(), *head.values()]
        optimiser = torch.optim.Adam(parameters, lr=float(self.learning_rate), weight_decay=float(self.weight_decay))
        targets = self._targets(memory)
        losses = torch.empty(int(self.train_steps))
        with torch.enable_grad():
            for step in range(int(self.train_steps)):
                batch = self._batch(len(memory), generator, device)
                loss = self._loss(
                    weights, head, inputs, next_inputs, memory.actions, targets, batch, float(action_weight), generator
                )
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                losses[step] = float(loss.detach())
        with torch.no_grad():
            embedded = _forward(self.embedding, weights, inputs)
            scale = 1.0
            if self.scale == "input":
                pairs = torch.Generator().manual_seed(int(self.seed) + 1)
                raw = _mean_pairwise_l1(situations, pairs)
                pairs = torch.Generator().manual_seed(int(self.seed) + 1)
                learned = _mean_pairwise_l1(embedded, pairs)
                scale = float(raw / learned) if float(learned) > 0 else 1.0
        return FittedEmbedding(self, mask, weights, scale, losses)

    def _initial_weights(
        self, D: int, d: int, device, generator: torch.Generator, n_sectors: int = 16
    ) -> dict[str, Tensor]:
        if self.embedding == "ring":
            kernels = torch.zeros(D // n_sectors, n_sectors)
            kernels[:, 0] = 1.0  # the identity: raw rings
            return {"kernels": kernels.to(device).requires_grad_()}
        if self.embedding == "linear":
            if d == D:
                out = torch.eye(D)
            else:
                out = torch.randn(D, d, generator=generator) / D**0.5
            return {"out": out.to(device).requires_grad_()}
        h = int(self.hidden_dim)
        return {
            "hidden": (torch.randn(D, h, generator=generator) / D**0.5).to(device).requires_grad_(),
            "hidden_bias": torch.zeros(h, device=device).requires_grad_(),
            "out": (torch.randn(h, d, generator=generator) / h**0.5).to(device).requires_grad_(),
        }

    def _head(self, d: int, D: int, device, generator: torch.Generator) -> dict[str, Tensor]:
        """The transition objective's decoder ``[phi, a] -> [s', count]`` (one hidden layer)."""
        if self.objective not in ("transition", "inverse"):
            return {}
        h = int(self.hidden_dim)
        n_in, n_out = (d + 2, D + 1) if self.objective == "transition" else (2 * d, 2)
        return {
            "w1": (torch.randn(n_in, h, generator=generator) / n_in**0.5).to(device).requires_grad_(),
            "b1": torch.zeros(h, device=device).requires_grad_(),
            "w2": (torch.randn(h, n_out, generator=generator) / h**0.5).to(device).requires_grad_(),
            "b2": torch.zeros(n_out, device=device).requires_grad_(),
        }

    def _targets(self, memory: LazyMemory) -> Tensor:
        if self.objective in ("utility", "inverse"):
            values = memory.utilities.to(torch.float32)
        else:
            values = memory.counts.to(torch.float32)
        if self.objective != "bisimulation":
            spread = values.std()
            values = (values - values.mean()) / (spread if float(spread) > 0 else 1.0)
        return values

    def _batch(self, n: int, generator: torch.Generator, device) -> Tensor:
        if n <= self.batch_size:
            return torch.arange(n, device=device)
        return torch.randperm(n, generator=generator)[: int(self.batch_size)].to(device)

    def _loss(self, weights, head, inputs, next_inputs, actions, targets, batch, action_weight, generator) -> Tensor:
        phi = _forward(self.embedding, weights, inputs)
        if self.objective in ("count", "utility"):
            distances = _pairwise_l1(phi[batch], phi)
            if self.objective == "utility":
                distances = distances + action_weight * _pairwise_l1(actions[batch], actions)
            # in units of the mean distance: the loss depends on the metric's shape, not its scale
            distances = distances / (self.bandwidth * distances.mean().clamp_min(1e-12))
            # leave one out: an entry never predicts itself
            distances[torch.arange(batch.shape[0], device=batch.device), batch] = float("inf")
            predicted = torch.softmax(-distances, dim=1) @ targets
            return ((predicted - targets[batch]) ** 2).mean()
        if self.objective in ("transition", "inverse"):
            if self.objective == "transition":
                given = torch.cat((phi[batch], actions[batch]), dim=1)
                wanted = torch.cat((next_inputs[batch], targets[batch, None]), dim=1)
            else:
                given = torch.cat((phi[batch], _forward(self.embedding, weights, next_inputs[batch])), dim=1)
                wanted = actions[batch]
            out = torch.relu(given @ head["w1"] + head["b1"]) @ head["w2"] + head["b2"]
            return ((out - wanted) ** 2).mean()
        # bisimulation: pairs (batch, a permutation of it)
        other = batch[torch.randperm(batch.shape[0], generator=generator).to(batch.device)]
        with torch.no_grad():
            phi_next = _forward(self.embedding, weights, next_inputs)
            wanted = (targets[batch] - targets[other]).abs() + self.discount * (
                phi_next[batch] - phi_next[other]
            ).abs().sum(-1)
        return (((phi[batch] - phi[other]).abs().sum(-1) - wanted) ** 2).mean()


def embed_memory(memory: LazyMemory, embedding: FittedEmbedding) -> LazyMemory:
    """The memory with situations and next situations embedded, (N, d) each (actions,
    utilities and counts unchanged): what the matchers search."""
    return memory._replace(situations=embedding(memory.situations), next_situations=embedding(memory.next_situations))


__all__ = [
    "EMBEDDINGS",
    "OBJECTIVES",
    "QUANTUM",
    "SCALES",
    "FittedEmbedding",
    "LearnedEmbedding",
    "embed_memory",
    "memory_digest",
]
