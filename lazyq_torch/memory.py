"""The lazy memory: situation-action tensors collected once by exploration (docs/design.md §3).

A :class:`LazyMemory` holds N entries, one per robot per exploration step:

==================  ========  =======  ====================================================
field               shape     dtype    meaning
==================  ========  =======  ====================================================
``situations``      (N, D)    float32  situation s_j before the action
``actions``         (N, 2)    float32  normalised action (rotation / pi, forward / max speed)
``next_situations`` (N, D)    float32  situation s'_j after the step
``utilities``       (N,)      int8     team reward of the step that followed a_j, in {-1, 0, 1}
``counts``          (N,)      int16    team count after the step (optional)
==================  ========  =======  ====================================================

Memories are saved as safetensors files with a JSON metadata header and a sha256 checksum of
every tensor and of the metadata, and loaded without ever unpickling anything;
:meth:`LazyMemory.load` checks the header against the file's size before it reads any tensor and
every checksum before it builds a memory, so a damaged or foreign file is refused with a
:class:`MemoryFileError` naming the path and the reason, and never half-loaded. The file format
lives in :mod:`lazyq_torch.memory_file` (reading) and :mod:`lazyq_torch.memory_write` (saving)
(docs/design.md §3.2), the simulator loop of :func:`explore` in
:mod:`lazyq_torch.exploration`; the file format's public names are importable from here too.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

import torch

from lazyq_torch.checks import all_finite
from lazyq_torch.exploration import collect
from lazyq_torch.memory_file import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_METADATA_DEPTH,
    MemoryFileError,
    MemoryFileNotFoundError,
    PathLike,
    inspect_file,
    json_depth,
    jsonable,
    loads_strict,
    metadata_checksum,
    read_memory_file,
    tensor_checksum,
)
from lazyq_torch.memory_write import remove_stale_temporaries, write_memory_file

__all__ = [
    "LazyMemory",
    "MemoryFileError",
    "MemoryFileNotFoundError",
    "explore",
    "inspect_file",
    "remove_stale_temporaries",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_METADATA_DEPTH",
    "metadata_checksum",
    "tensor_checksum",
]

_INT16_MAX = 32767


def _as_tensor(name: str, value: Any, device: Optional[torch.device]) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        tensor = value.detach()
    else:
        try:
            tensor = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{name}: cannot convert {type(value).__name__} to a tensor ({exc})") from None
    if device is not None:
        tensor = tensor.to(device)
    if tensor.is_complex():
        raise ValueError(f"{name}: complex values are not allowed")
    return tensor


@dataclass(frozen=True, eq=False, kw_only=True)
class LazyMemory:
    """A frozen lazy memory of N entries with situations of dimension D (docs/design.md §3).

    Construction validates and converts: ``situations`` and ``next_situations`` (N, D) and
    ``actions`` (N, 2) become float32 and must be finite, actions in [-1, 1] x [0, 1];
    ``utilities`` (N,) must hold only -1, 0, 1 and become int8; ``counts`` (N,), when given,
    must be non-negative integers below 2**15 and become int16. Every tensor is moved to the
    device of ``situations``. ``metadata`` must be JSON-serialisable, its dicts and lists nested at
    most ``MAX_METADATA_DEPTH`` (100) levels deep (what a memory file holds); it is stored as its JSON
    round trip (tuples become lists) and the derived keys ``n_entries`` (N) and
    ``situation_dim`` (D) are set from the tensors. Any violation raises ``ValueError`` naming the
    field and the expected shape.

    Args:
        situations: (N, D) float32, situations before each action.
        actions: (N, 2) float32, normalised actions (rotation / pi, forward / max speed).
        next_situations: (N, D) float32, situations after each step.
        utilities: (N,) int8 in {-1, 0, 1}, the team reward that followed each action.
        counts: (N,) int16 or None, the team count after each step.
        metadata: JSON-serialisable dict or None (see :func:`~lazyq_torch.exploration.explore` for the keys it writes).

    Example:
        >>> memory = LazyMemory(situations=torch.zeros(3, 4), actions=torch.zeros(3, 2),
        ...                     next_situations=torch.zeros(3, 4), utilities=torch.tensor([1, 0, -1]))
        >>> len(memory), memory.dim, memory.utilities.dtype
        (3, 4, torch.int8)
    """

    situations: torch.Tensor
    actions: torch.Tensor
    next_situations: torch.Tensor
    utilities: torch.Tensor
    counts: Optional[torch.Tensor] = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        situations = _as_tensor("situations", self.situations, None)
        device = situations.device
        if situations.ndim != 2:
            raise ValueError(f"situations must have shape (N, D), got {tuple(situations.shape)}")
        n, d = situations.shape
        if d < 1:
            raise ValueError(f"situations must have shape (N, D) with D >= 1, got {tuple(situations.shape)}")
        situations = situations.to(torch.float32)
        actions = _as_tensor("actions", self.actions, device)
        next_situations = _as_tensor("next_situations", self.next_situations, device)
        utilities = _as_tensor("utilities", self.utilities, device)
        if tuple(actions.shape) != (n, 2):
            raise ValueError(f"actions must have shape (N, 2) = ({n}, 2), got {tuple(actions.shape)}")
        if tuple(next_situations.shape) != (n, d):
            raise ValueError(f"next_situations must have shape (N, D) = ({n}, {d}), got {tuple(next_situations.shape)}")
        if tuple(utilities.shape) != (n,):
            raise ValueError(f"utilities must have shape (N,) = ({n},), got {tuple(utilities.shape)}")
        actions = actions.to(torch.float32)
        next_situations = next_situations.to(torch.float32)
        for name, tensor in (("situations", situations), ("actions", actions), ("next_situations", next_situations)):
            if not all_finite(tensor):
                raise ValueError(f"{name} must be finite, found NaN or infinity")
        rotation, forward = actions[:, 0], actions[:, 1]
        if not bool(((rotation.abs() <= 1) & (forward >= 0) & (forward <= 1)).all()):
            raise ValueError("actions must lie in [-1, 1] x [0, 1] (normalised rotation, forward)")
        if utilities.dtype == torch.bool or not bool(((utilities == -1) | (utilities == 0) | (utilities == 1)).all()):
            raise ValueError("utilities must hold only -1, 0 and 1, shape (N,)")
        utilities = utilities.to(torch.int8)
        counts = self.counts
        if counts is not None:
            counts = _as_tensor("counts", counts, device)
            if tuple(counts.shape) != (n,):
                raise ValueError(f"counts must have shape (N,) = ({n},), got {tuple(counts.shape)}")
            if counts.dtype == torch.bool:
                raise ValueError("counts must be integers, shape (N,), got bool")
            if counts.is_floating_point() and not bool((torch.isfinite(counts) & (counts == counts.round())).all()):
                raise ValueError("counts must be finite integers, shape (N,)")
            if n and not bool(((counts >= 0) & (counts <= _INT16_MAX)).all()):
                raise ValueError(f"counts must lie in [0, {_INT16_MAX}] (int16), shape (N,)")
            counts = counts.to(torch.int16)
        metadata = {} if self.metadata is None else self.metadata
        if not isinstance(metadata, Mapping):
            raise ValueError(f"metadata must be a dict or None, got {type(metadata).__name__}")
        if json_depth(metadata) > MAX_METADATA_DEPTH:  # also a dict that contains itself
            raise ValueError(
                f"metadata must nest dicts and lists at most {MAX_METADATA_DEPTH} levels deep "
                "(what a memory file can hold)"
            )
        try:
            metadata = loads_strict(json.dumps(jsonable(dict(metadata)), allow_nan=False))
            if json_depth(metadata) > MAX_METADATA_DEPTH:  # tensors became lists
                raise ValueError(f"dicts, lists and tensors nested more than {MAX_METADATA_DEPTH} levels deep")
        except (TypeError, ValueError) as exc:
            raise ValueError(f"metadata must be JSON-serialisable with finite numbers ({exc})") from None
        n_sectors = metadata.get("n_sectors")
        if n_sectors is not None and (isinstance(n_sectors, bool) or not isinstance(n_sectors, int) or n_sectors < 1):
            raise ValueError(f"metadata['n_sectors'] must be a positive int or None, got {n_sectors!r}")
        metadata["n_entries"] = int(n)
        metadata["situation_dim"] = int(d)
        for name, value in (
            ("situations", situations.contiguous()),
            ("actions", actions.contiguous()),
            ("next_situations", next_situations.contiguous()),
            ("utilities", utilities.contiguous()),
            ("counts", None if counts is None else counts.contiguous()),
            ("metadata", metadata),
        ):
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ basic properties
    def __len__(self) -> int:
        return int(self.situations.shape[0])

    @property
    def dim(self) -> int:
        """D, the situation dimension."""
        return int(self.situations.shape[1])

    @property
    def n_sectors(self) -> Optional[int]:
        """S, the number of sectors per ring, from the metadata (None when unknown)."""
        return self.metadata.get("n_sectors")

    @property
    def device(self) -> torch.device:
        return self.situations.device

    def __repr__(self) -> str:
        return (
            f"LazyMemory(N={len(self)}, D={self.dim}, device={self.device}, "
            f"counts={'yes' if self.counts is not None else 'no'}, n_sectors={self.n_sectors})"
        )

    def __eq__(self, other: object) -> bool:
        """Exact equality: same dtypes, shapes, values (on CPU) and metadata."""
        if not isinstance(other, LazyMemory):
            return NotImplemented
        if (self.counts is None) != (other.counts is None) or self.metadata != other.metadata:
            return False
        pairs = [
            (self.situations, other.situations),
            (self.actions, other.actions),
            (self.next_situations, other.next_situations),
            (self.utilities, other.utilities),
        ]
        if self.counts is not None:
            pairs.append((self.counts, other.counts))
        return all(a.dtype == b.dtype and torch.equal(a.cpu(), b.cpu()) for a, b in pairs)

    __hash__ = None  # type: ignore[assignment]

    def _replace(self, **changes: Any) -> "LazyMemory":
        fields = dict(
            situations=self.situations,
            actions=self.actions,
            next_situations=self.next_situations,
            utilities=self.utilities,
            counts=self.counts,
            metadata=self.metadata,
        )
        fields.update(changes)
        return LazyMemory(**fields)

    # ------------------------------------------------------------------ derived memories
    def to(self, device: Union[str, torch.device]) -> "LazyMemory":
        """The same memory with every tensor on ``device``."""
        device = torch.device(device)
        return self._replace(
            situations=self.situations.to(device),
            actions=self.actions.to(device),
            next_situations=self.next_situations.to(device),
            utilities=self.utilities.to(device),
            counts=None if self.counts is None else self.counts.to(device),
        )

    def __getitem__(self, index: Union[slice, torch.Tensor, list]) -> "LazyMemory":
        """A memory of the selected entries (a slice, an int64 index tensor or a bool mask (N,))."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        if not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.device)
            if index.dtype != torch.bool:
                index = index.to(torch.int64)
        return self._replace(
            situations=self.situations[index],
            actions=self.actions[index],
            next_situations=self.next_situations[index],
            utilities=self.utilities[index],
            counts=None if self.counts is None else self.counts[index],
        )

    def truncate(self, n: int) -> "LazyMemory":
        """The first ``n`` entries (e.g. memories of size 100..900 from one exploration, Fig. 9).

        Raises:
            ValueError: if ``n`` is negative or larger than N.
        """
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= len(self):
            raise ValueError(f"truncate: n must be an int in [0, N={len(self)}], got {n!r}")
        return self[:n]

    def select_dims(self, d: int) -> "LazyMemory":
        """A memory with only the first ``d`` situation components (d = 16: the targets ring).

        Returns:
            LazyMemory with situations and next_situations (N, d).
        """
        if isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= self.dim:
            raise ValueError(f"select_dims: d must be an int in [1, D={self.dim}], got {d!r}")
        return self._replace(situations=self.situations[:, :d], next_situations=self.next_situations[:, :d])

    def keys(self, action_weight: float = 1.0) -> torch.Tensor:
        """The key space of the similar sets (docs/design.md §4): ``[s, w * a]``.

        Returns:
            (N, D + 2) float32 on the memory's device.
        """
        return torch.cat([self.situations, float(action_weight) * self.actions], dim=1)

    def utility_fractions(self) -> dict:
        """Class fractions of the whole memory, ``{"positive": p+, "null": p0, "negative": p-}``.

        Raises:
            ValueError: for an empty memory.
        """
        n = len(self)
        if n == 0:
            raise ValueError("utility_fractions of an empty memory")
        counts = torch.stack([(self.utilities == value).sum() for value in (1, 0, -1)]).tolist()
        return {"positive": counts[0] / n, "null": counts[1] / n, "negative": counts[2] / n}

    # ------------------------------------------------------------------ persistence
    def _file_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {
            "situations": self.situations.cpu().contiguous(),
            "actions": self.actions.cpu().contiguous(),
            "next_situations": self.next_situations.cpu().contiguous(),
            "utilities": self.utilities.cpu().contiguous(),
        }
        if self.counts is not None:
            tensors["counts"] = self.counts.cpu().contiguous()
        return tensors

    def save(self, path: PathLike) -> None:
        """Write the memory as a safetensors file, atomically and deterministically (docs/design.md §3.2).

        The file is a plain safetensors file, written by the ``safetensors`` library, whose
        ``__metadata__`` holds the format name and version, the memory's metadata as JSON with
        sorted keys, and a sha256 checksum of every tensor (its name, dtype, shape and bytes) and
        of the metadata, so that :meth:`load` refuses a file whose bytes changed. The same memory
        always gives the same bytes. Any memory that can be constructed can be saved and loaded
        again, an empty one (N = 0) included, unless its metadata would make a header of more than
        16 MiB (a ``ValueError``, and nothing is written).

        The bytes go to one temporary file of our own in the target's directory, named
        ``.<name>.lazyq-tmp-<pid>-<random>`` (created exclusively, mode 0600), which is fsynced,
        then renamed over ``path`` (``os.replace``) and the directory fsynced: an interrupted save
        leaves any previous file at ``path`` intact, and the temporary file is removed on any
        exception. A temporary file left by a save that was killed (its process is gone, or it is
        older than a day) is removed by the next save to the same path.
        """
        metadata_text = json.dumps(self.metadata, allow_nan=False, sort_keys=True)
        write_memory_file(path, self._file_tensors(), metadata_text)

    @classmethod
    def load(
        cls, path: PathLike, device: Union[str, torch.device] = "cpu", *, allow_unverified: bool = False
    ) -> "LazyMemory":
        """Read a memory saved by :meth:`save`; never unpickles anything.

        The path must be a regular file (a directory, FIFO, socket or device is refused before it
        is opened, and it is opened non-blocking). The 8-byte header length and the JSON header
        (at most 16 MiB) are read first and checked in full: format name and version, tensor
        names, dtypes and shapes, byte ranges contiguous, in the writer's order, matching
        dtype x shape and the file's size. Then safetensors validates the header on its own and
        reads each tensor straight into its own buffer (a load takes about the file's size in
        memory), and every checksum is verified; then the metadata (at most
        ``MAX_METADATA_DEPTH`` levels of dicts and lists) and the values (finite, utilities in
        {-1, 0, 1}, ...) are validated.

        Files of format version 1 (written before checksums) are refused unless
        ``allow_unverified=True``; re-save such a file once to upgrade it:
        ``LazyMemory.load(path, allow_unverified=True).save(path)``.

        Raises:
            MemoryFileNotFoundError: if ``path`` does not exist.
            MemoryFileError: a ``ValueError`` whose message contains the path and the reason, for an
                empty, truncated, corrupt (checksum mismatch), foreign, newer-version,
                inconsistent or non-regular file.
        """
        tensors, metadata = read_memory_file(path, allow_unverified)
        try:
            memory = cls(**tensors, metadata=metadata)
        except ValueError as exc:
            raise MemoryFileError(f"cannot load lazy memory {os.fspath(path)!r}: {exc}") from None
        return memory.to(device) if torch.device(device) != memory.device else memory


def explore(sim, policy, n_steps: int, situation_dim: Optional[int] = None, progress: bool = False) -> LazyMemory:
    """Build a lazy memory by running ``policy`` in ``sim`` for ``n_steps`` (docs/design.md §3).

    ``explore`` starts a fresh episode: it calls ``situations = sim.reset()`` (with the
    simulator's own seed) once, then each step ``actions = policy.act(situations, sim)`` and
    ``result = sim.step(actions)``. For every env e and robot r it records the situation before
    the step, the action (normalised, clipped to [-1, 1] x [0, 1]), ``result.situations``, the
    team reward ``result.reward[e]`` as the utility of every robot of the team (the global
    reward: the "distribution" problem) and the count ``result.count[e]``. Entries are flattened
    in (step, env, robot) order into buffers preallocated on ``sim.device``.

    Args:
        sim: a ``CMOMMT``-like simulator (E envs, R robots, situations (E, R, D_sim)).
        policy: anything with ``act(situations (E, R, D_sim), sim) -> actions (E, R, 2)``.
        n_steps: T >= 1, the number of steps.
        situation_dim: keep only the first d components (16: the targets ring); None keeps D_sim.
        progress: show a tqdm progress bar.

    Returns:
        LazyMemory with N = T * E * R entries, situations (N, D), D = situation_dim or D_sim, and
        metadata ``{"n_sectors", "situation_dim", "n_entries", "sensor_range" (list of R),
        "robot_max_speed" (list of R), "exploration": {"n_steps", "n_envs", "n_robots",
        "n_targets", "arena_radius", "static_targets", "seed", "policy", "sim"}}``.
    """
    return LazyMemory(**collect(sim, policy, n_steps, situation_dim, progress))
