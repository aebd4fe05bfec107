"""A situation embedding learned from the lazy memory alone (docs/design.md §4.5; the study: docs/beyond.md).

:class:`LearnedEmbedding` is the configuration (``conf/policy/lazy_learned*.yaml``); its
:meth:`~LearnedEmbedding.fit` trains ``phi: (..., D) -> (..., d)`` on a memory's tensors and returns a
:class:`FittedEmbedding`; :func:`embed_memory` applies it to a memory.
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
"""The embedding's output grid: its L1 sums below 4096 are exact in float32 (docs/design.md §4.5)."""

_FITTED: "OrderedDict[tuple, FittedEmbedding]" = OrderedDict()
_FITTED_MAX = 16
"""The last embeddings trained in this process, by (spec, action weight, device, memory digest)."""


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
    """``value`` if an int >= low; stricter than ``lazy.rule._integer``, which accepts 3.0."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _number(name: str, value, low: float, high: float | None = None, low_open: bool = False) -> float:
    """``value`` if a number in [low, high) (``(low`` when ``low_open``; no high: up to inf included)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value == value
    if not (ok and (value > low if low_open else value >= low) and (high is None or value < high)):
        high_text = "inf" if high is None else f"{high:g}"
        raise ValueError(f"{name} must be a number in {'(' if low_open else '['}{low:g}, {high_text}), got {value!r}")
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


def _trainable(rows: int, cols: int, generator: torch.Generator, device) -> Tensor:
    """A seeded random (rows, cols) weight of variance 1 / rows on ``device``, to be trained."""
    return (torch.randn(rows, cols, generator=generator) / rows**0.5).to(device).requires_grad_()


def _mean_pairwise_l1(x: Tensor, seed: int, n_pairs: int = 4096) -> Tensor:
    generator = torch.Generator().manual_seed(seed)
    i = torch.randint(0, x.shape[0], (n_pairs,), generator=generator).to(x.device)
    j = torch.randint(0, x.shape[0], (n_pairs,), generator=generator).to(x.device)
    return (x[i] - x[j]).abs().sum(-1).mean()


@dataclasses.dataclass(frozen=True)
class LearnedEmbedding:
    """How to learn a situation embedding from a memory (docs/design.md §4.5).

    Args:
        embedding: one of :data:`EMBEDDINGS` (``"linear"``, ``"mlp"``, ``"ring"``).
        objective: one of :data:`OBJECTIVES` (``"count"``, ``"utility"``, ``"transition"``, ``"inverse"``,
            ``"bisimulation"``).
        embedding_dim: d >= 1; None: d = D (the linear map then starts at the identity).
        hidden_dim: width of the mlp's hidden layer (and of the transition / inverse decoder).
        train_steps: Adam steps (>= 1).
        learning_rate: Adam's step size (> 0).
        weight_decay: L2 penalty on the weights (>= 0).
        batch_size: entries per step; the whole memory when it is smaller.
        max_train_entries: a larger memory is subsampled (seeded) to this many entries for training.
        discount: of the bisimulation objective, in [0, 1).
        bandwidth: of the kernel objectives (> 0), in units of the mean distance.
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
        for name, options in (("embedding", EMBEDDINGS), ("objective", OBJECTIVES), ("scale", SCALES)):
            if getattr(self, name) not in options:
                raise ValueError(f"{name} must be one of {options}, got {getattr(self, name)!r}")
        if self.embedding_dim is not None:
            _integer("embedding_dim", self.embedding_dim, 1)
        for name in ("hidden_dim", "train_steps", "batch_size"):
            _integer(name, getattr(self, name), 1)
        _integer("max_train_entries", self.max_train_entries, 2)
        _integer("seed", self.seed, 0)
        _number("learning_rate", self.learning_rate, 0.0, low_open=True)
        _number("weight_decay", self.weight_decay, 0.0)
        _number("discount", self.discount, 0.0, 1.0)
        _number("bandwidth", self.bandwidth, 0.0, low_open=True)

    def fit(self, memory: LazyMemory, action_weight: float = 1.0) -> FittedEmbedding:
        """Train the embedding on ``memory`` (its tensors only), or return the one already trained on it.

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
        if key not in _FITTED:
            _FITTED[key] = self._fit(memory, float(action_weight))
            while len(_FITTED) > _FITTED_MAX:
                _FITTED.popitem(last=False)
        return _FITTED[key]

    def _fit(self, memory: LazyMemory, action_weight: float) -> FittedEmbedding:
        """Train without the cache, on one torch thread on CPU (docs/design.md §4.5)."""
        with torch_threads(1 if memory.device.type == "cpu" else None):
            device = memory.device
            generator = torch.Generator().manual_seed(int(self.seed))
            if len(memory) > self.max_train_entries:
                memory = memory[torch.randperm(len(memory), generator=generator)[: self.max_train_entries].to(device)]
            n = len(memory)
            situations, next_situations = memory.situations, memory.next_situations
            D = situations.shape[1]
            d = D if self.embedding_dim is None else int(self.embedding_dim)
            n_sectors = int(memory.n_sectors or 16)
            if self.embedding == "ring" and (D % n_sectors or d != D):
                raise ValueError(
                    f"embedding='ring' needs embedding_dim null and a situation dimension D={D} that is a "
                    f"multiple of the ring's {n_sectors} sectors"
                )
            both = torch.cat((situations, next_situations))
            mask = (both.amax(0) > both.amin(0)).to(torch.float32)  # components that never vary are dropped
            inputs, next_inputs = situations * mask, next_situations * mask
            weights = self._initial_weights(D, d, device, generator, n_sectors)
            head = self._head(d, D, device, generator)
            optimiser = torch.optim.Adam(
                [*weights.values(), *head.values()], lr=float(self.learning_rate), weight_decay=float(self.weight_decay)
            )
            values = memory.utilities if self.objective in ("utility", "inverse") else memory.counts
            targets = values.to(torch.float32)
            if self.objective != "bisimulation":
                spread = targets.std()
                targets = (targets - targets.mean()) / (spread if float(spread) > 0 else 1.0)
            losses = torch.empty(int(self.train_steps))
            with torch.enable_grad():
                for step in range(int(self.train_steps)):
                    if n <= self.batch_size:
                        batch = torch.arange(n, device=device)
                    else:
                        batch = torch.randperm(n, generator=generator)[: int(self.batch_size)].to(device)
                    loss = self._loss(
                        weights, head, inputs, next_inputs, memory.actions, targets, batch, action_weight, generator
                    )
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    losses[step] = float(loss.detach())
            with torch.no_grad():
                scale = 1.0
                if self.scale == "input":
                    learned = _mean_pairwise_l1(_forward(self.embedding, weights, inputs), int(self.seed) + 1)
                    raw = _mean_pairwise_l1(situations, int(self.seed) + 1)
                    scale = float(raw / learned) if float(learned) > 0 else 1.0
            return FittedEmbedding(self, mask, weights, scale, losses)

    def _initial_weights(self, D: int, d: int, device, generator: torch.Generator, n_sectors: int) -> dict[str, Tensor]:
        if self.embedding == "ring":
            kernels = torch.zeros(D // n_sectors, n_sectors)
            kernels[:, 0] = 1.0  # the identity: raw rings
            return {"kernels": kernels.to(device).requires_grad_()}
        if self.embedding == "linear" and d == D:
            return {"out": torch.eye(D).to(device).requires_grad_()}
        if self.embedding == "linear":
            return {"out": _trainable(D, d, generator, device)}
        h = int(self.hidden_dim)
        return {
            "hidden": _trainable(D, h, generator, device),
            "hidden_bias": torch.zeros(h, device=device).requires_grad_(),
            "out": _trainable(h, d, generator, device),
        }

    def _head(self, d: int, D: int, device, generator: torch.Generator) -> dict[str, Tensor]:
        """The decoder of the transition (``[phi, a] -> [s', count]``) or inverse objective."""
        if self.objective not in ("transition", "inverse"):
            return {}
        h = int(self.hidden_dim)
        n_in, n_out = (d + 2, D + 1) if self.objective == "transition" else (2 * d, 2)
        return {
            "w1": _trainable(n_in, h, generator, device),
            "b1": torch.zeros(h, device=device).requires_grad_(),
            "w2": _trainable(h, n_out, generator, device),
            "b2": torch.zeros(n_out, device=device).requires_grad_(),
        }

    def _loss(self, weights, head, inputs, next_inputs, actions, targets, batch, action_weight, generator) -> Tensor:
        phi = _forward(self.embedding, weights, inputs)
        if self.objective in ("count", "utility"):
            distances = torch.cdist(phi[batch], phi, p=1.0)
            if self.objective == "utility":
                distances = distances + action_weight * torch.cdist(actions[batch], actions, p=1.0)
            distances = distances / (self.bandwidth * distances.mean().clamp_min(1e-12))
            distances[torch.arange(batch.shape[0], device=batch.device), batch] = float("inf")  # leave one out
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
        # bisimulation: pairs (batch, a permutation of it), the target held fixed
        other = batch[torch.randperm(batch.shape[0], generator=generator).to(batch.device)]
        with torch.no_grad():
            phi_next = _forward(self.embedding, weights, next_inputs)
            next_distances = (phi_next[batch] - phi_next[other]).abs().sum(-1)
            wanted = (targets[batch] - targets[other]).abs() + self.discount * next_distances
        return (((phi[batch] - phi[other]).abs().sum(-1) - wanted) ** 2).mean()


def embed_memory(memory: LazyMemory, embedding: FittedEmbedding) -> LazyMemory:
    """The memory with situations and next situations embedded, (N, d) each (the rest unchanged)."""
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
