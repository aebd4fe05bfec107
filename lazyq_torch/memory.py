"""The lazy memory: situation-action tensors collected once by exploration (DESIGN.md section 3).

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

Memories are saved as safetensors files with a JSON metadata header and loaded without ever
unpickling anything; :meth:`LazyMemory.load` validates the whole file before it builds a memory,
so a damaged or foreign file is refused with a :class:`MemoryFileError` naming the path and the
reason, and never half-loaded.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tempfile
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

import torch
import safetensors.torch

from lazyq_torch.checks import all_finite

__all__ = ["LazyMemory", "MemoryFileError", "explore", "FORMAT_NAME", "FORMAT_VERSION"]

FORMAT_NAME = "lazyq_torch.memory"
FORMAT_VERSION = "1"

PathLike = Union[str, "os.PathLike[str]"]

# Tensor name -> (safetensors dtype string, torch dtype, number of dimensions).
_REQUIRED = {
    "situations": ("F32", torch.float32, 2),
    "actions": ("F32", torch.float32, 2),
    "next_situations": ("F32", torch.float32, 2),
    "utilities": ("I8", torch.int8, 1),
}
_OPTIONAL = {"counts": ("I16", torch.int16, 1)}
_ITEMSIZE = {"F32": 4, "I8": 1, "I16": 2}
_INT16_MAX = 32767
# Metadata keys derived from the tensors; always overwritten at construction.
_DERIVED_KEYS = ("n_entries", "situation_dim")
# A header longer than this is certainly not ours (ours are a few kB).
_MAX_HEADER_BYTES = 16 * 1024 * 1024


class MemoryFileError(ValueError):
    """A memory file that cannot be loaded: the message names the path and the reason."""


class MemoryFileNotFoundError(MemoryFileError, FileNotFoundError):
    """The memory file does not exist (both a :class:`MemoryFileError` and a FileNotFoundError)."""


def _json_strict_constant(name: str):
    raise ValueError(f"non-finite number {name} in JSON")


def _json_no_duplicates(pairs):
    result = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"duplicate JSON key {key!r}")
        result[key] = value
    return result


def _loads_strict(text: str):
    return json.loads(text, parse_constant=_json_strict_constant, object_pairs_hook=_json_no_duplicates)


def _jsonable(value: Any) -> Any:
    """Plain JSON values (tensors to lists, devices to strings, tuples to lists)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, torch.device):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and not isinstance(value, (str, bytes)):
        try:  # numpy scalars
            return value.item()
        except (TypeError, ValueError):
            pass
    return value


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
    """A frozen lazy memory of N entries with situations of dimension D (DESIGN.md section 3).

    Construction validates and converts: ``situations`` and ``next_situations`` (N, D) and
    ``actions`` (N, 2) become float32 and must be finite, actions in [-1, 1] x [0, 1];
    ``utilities`` (N,) must hold only -1, 0, 1 and become int8; ``counts`` (N,), when given,
    must be non-negative integers below 2**15 and become int16. Every tensor is moved to the
    device of ``situations``. ``metadata`` must be JSON-serialisable; it is stored as its JSON
    round trip (tuples become lists) and the derived keys ``n_entries`` (N) and
    ``situation_dim`` (D) are set from the tensors. Any violation raises ``ValueError`` naming the
    field and the expected shape.

    Args:
        situations: (N, D) float32, situations before each action.
        actions: (N, 2) float32, normalised actions (rotation / pi, forward / max speed).
        next_situations: (N, D) float32, situations after each step.
        utilities: (N,) int8 in {-1, 0, 1}, the team reward that followed each action.
        counts: (N,) int16 or None, the team count after each step.
        metadata: JSON-serialisable dict or None (see :func:`explore` for the keys it writes).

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
            raise ValueError(
                f"next_situations must have shape (N, D) = ({n}, {d}), got {tuple(next_situations.shape)}"
            )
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
        try:
            metadata = _loads_strict(json.dumps(_jsonable(dict(metadata)), allow_nan=False))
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
        """The key space of the similar sets (DESIGN.md section 4): ``[s, w * a]``.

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
    def _header(self) -> dict:
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "metadata": json.dumps(self.metadata, allow_nan=False, sort_keys=True),
        }

    def save(self, path: PathLike) -> None:
        """Write the memory as a safetensors file, atomically.

        The tensors go to a temporary file in the same directory, which is flushed and fsynced,
        then renamed over ``path`` (``os.replace``) and the directory fsynced: an interrupted
        save leaves any previous file at ``path`` intact and no temporary file behind.
        """
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        tensors = {
            "situations": self.situations.cpu().contiguous(),
            "actions": self.actions.cpu().contiguous(),
            "next_situations": self.next_situations.cpu().contiguous(),
            "utilities": self.utilities.cpu().contiguous(),
        }
        if self.counts is not None:
            tensors["counts"] = self.counts.cpu().contiguous()
        handle, tmp_path = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
        os.close(handle)
        try:
            safetensors.torch.save_file(tensors, tmp_path, metadata=self._header())
            with open(tmp_path, "rb+") as written:
                written.flush()
                os.fsync(written.fileno())
            try:
                mode = os.stat(path).st_mode & 0o777
            except FileNotFoundError:
                mode = 0o644
            os.chmod(tmp_path, mode)
            os.replace(tmp_path, path)
        except BaseException:
            try:
                os.unlink(tmp_path)
            except FileNotFoundError:
                pass
            raise
        _fsync_directory(directory)

    @classmethod
    def load(cls, path: PathLike, device: Union[str, torch.device] = "cpu") -> "LazyMemory":
        """Read a memory saved by :meth:`save`; never unpickles anything.

        The whole file is validated (header, format name and version, tensor names, dtypes,
        shapes, byte ranges, finite values, utilities in {-1, 0, 1}) before the memory is built.

        Raises:
            MemoryFileNotFoundError: if ``path`` does not exist.
            MemoryFileError: a ``ValueError`` whose message contains the path and the reason, for an
                empty, truncated, corrupt, foreign, newer-version or inconsistent file.
        """
        path_str = os.fspath(path)

        def fail(reason: str) -> MemoryFileError:
            return MemoryFileError(f"cannot load lazy memory {path_str!r}: {reason}")

        try:
            with open(path_str, "rb") as source:
                data = source.read()
        except FileNotFoundError:
            raise MemoryFileNotFoundError(f"cannot load lazy memory {path_str!r}: no such file") from None
        except OSError as exc:
            raise fail(f"cannot read the file ({exc.strerror or exc})") from None
        tensors, header_metadata = _parse_safetensors(data, fail)
        try:
            metadata = _loads_strict(header_metadata["metadata"])
        except (ValueError, RecursionError) as exc:
            raise fail(f"corrupt metadata JSON ({exc})") from None
        if not isinstance(metadata, dict):
            raise fail("corrupt metadata: the metadata JSON is not an object")
        n, d = tensors["situations"].shape
        for key, expected in (("n_entries", n), ("situation_dim", d)):
            if key in metadata and metadata[key] != expected:
                raise fail(f"inconsistent metadata: {key} = {metadata[key]!r} but the tensors give {expected}")
        try:
            memory = cls(**tensors, metadata=metadata)
        except ValueError as exc:
            raise fail(str(exc)) from None
        return memory.to(device) if torch.device(device) != memory.device else memory


def _fsync_directory(directory: str) -> None:
    try:
        handle = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. platforms without directory handles
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


def _parse_safetensors(data: bytes, fail) -> tuple[dict, dict]:
    """Validate a safetensors byte string as a lazy memory file; return its tensors and metadata.

    The header is checked here in full (so that the safetensors decoder only ever sees a
    well-formed file); the tensors are then decoded by ``safetensors.torch.load``.
    """
    if len(data) == 0:
        raise fail("empty file (0 bytes)")
    if len(data) < 8:
        raise fail(f"truncated file ({len(data)} bytes, no safetensors header length)")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len == 0 or header_len > _MAX_HEADER_BYTES:
        raise fail(f"corrupt header (header length {header_len})")
    if 8 + header_len > len(data):
        raise fail(f"truncated file (header of {header_len} bytes, file of {len(data)} bytes)")
    try:
        header = _loads_strict(data[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise fail(f"corrupt header ({exc})") from None
    if not isinstance(header, dict):
        raise fail("corrupt header (not a JSON object)")
    header_metadata = header.pop("__metadata__", None)
    if not isinstance(header_metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in header_metadata.items()
    ):
        raise fail(f"not a lazy memory file (no string metadata with format {FORMAT_NAME!r})")
    if header_metadata.get("format") != FORMAT_NAME:
        raise fail(f"not a lazy memory file (format {header_metadata.get('format')!r}, expected {FORMAT_NAME!r})")
    version = header_metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise fail(f"unsupported format_version {version!r} (this version reads {FORMAT_VERSION!r})")
    if "metadata" not in header_metadata:
        raise fail("corrupt header (no metadata entry)")

    known = {**_REQUIRED, **_OPTIONAL}
    unknown = sorted(set(header) - set(known))
    if unknown:
        raise fail(f"unexpected tensors {unknown}")
    missing = sorted(set(_REQUIRED) - set(header))
    if missing:
        raise fail(f"missing tensors {missing}")
    data_len = len(data) - 8 - header_len
    ranges = []
    shapes = {}
    for name, info in header.items():
        st_dtype, _, ndim = known[name]
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise fail(f"corrupt header entry for tensor {name!r}")
        if info["dtype"] != st_dtype:
            raise fail(f"wrong dtype for {name}: {info['dtype']!r}, expected {st_dtype}")
        shape, offsets = info["shape"], info["data_offsets"]
        if not (
            isinstance(shape, list)
            and len(shape) == ndim
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
        ):
            raise fail(f"wrong shape for {name}: {shape!r}, expected {ndim} dimensions")
        if not (
            isinstance(offsets, list)
            and len(offsets) == 2
            and all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
            and 0 <= offsets[0] <= offsets[1]
        ):
            raise fail(f"corrupt data offsets for {name}: {offsets!r}")
        if offsets[1] - offsets[0] != math.prod(shape) * _ITEMSIZE[st_dtype]:
            raise fail(f"corrupt data offsets for {name}: {offsets!r} do not match shape {shape}")
        if offsets[1] > data_len:
            raise fail(f"truncated file (tensor {name} ends at byte {offsets[1]} of a {data_len}-byte data section)")
        ranges.append((offsets[0], offsets[1], name))
        shapes[name] = tuple(shape)
    position = 0
    for start, end, name in sorted(ranges):
        if start != position:
            raise fail(f"corrupt data offsets (tensor {name} starts at {start}, expected {position})")
        position = end
    if position != data_len:
        raise fail(f"corrupt file ({data_len - position} unexpected bytes after the tensor data)")

    n, d = shapes["situations"]
    expected_shapes = {
        "situations": (n, d),
        "actions": (n, 2),
        "next_situations": (n, d),
        "utilities": (n,),
        "counts": (n,),
    }
    for name, shape in shapes.items():
        if shape != expected_shapes[name]:
            raise fail(f"inconsistent shapes: {name} is {shape}, expected {expected_shapes[name]}")
    if d < 1:
        raise fail(f"inconsistent shapes: situations is {(n, d)}, expected D >= 1")
    try:
        tensors = safetensors.torch.load(data)
    except BaseException as exc:  # safetensors may raise a Rust panic (a BaseException)
        if isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError)):
            raise
        raise fail(f"corrupt safetensors data ({type(exc).__name__}: {exc})") from None
    for name, (_, torch_dtype, _) in known.items():
        if name in tensors and (tensors[name].dtype != torch_dtype or tuple(tensors[name].shape) != shapes[name]):
            raise fail(f"corrupt safetensors data for {name}")
    return tensors, header_metadata


def explore(sim, policy, n_steps: int, situation_dim: Optional[int] = None, progress: bool = False) -> LazyMemory:
    """Build a lazy memory by running ``policy`` in ``sim`` for ``n_steps`` (DESIGN.md section 3).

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
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")
    situations = torch.as_tensor(sim.reset())
    device = torch.device(getattr(sim, "device", situations.device))
    situations = situations.to(device=device, dtype=torch.float32)
    if situations.ndim != 3:
        raise ValueError(f"sim.reset() must return situations (E, R, D), got {tuple(situations.shape)}")
    n_envs, n_robots, full_dim = situations.shape
    dim = full_dim if situation_dim is None else situation_dim
    if isinstance(dim, bool) or not isinstance(dim, int) or not 1 <= dim <= full_dim:
        raise ValueError(f"situation_dim must be an int in [1, {full_dim}] or None, got {situation_dim!r}")

    shape = (n_steps, n_envs, n_robots)
    buffer_situations = torch.empty(*shape, dim, dtype=torch.float32, device=device)
    buffer_next = torch.empty(*shape, dim, dtype=torch.float32, device=device)
    buffer_actions = torch.empty(*shape, 2, dtype=torch.float32, device=device)
    buffer_utilities = torch.empty(*shape, dtype=torch.int8, device=device)
    buffer_counts = torch.empty(*shape, dtype=torch.int16, device=device)
    low = torch.tensor([-1.0, 0.0], device=device)
    high = torch.tensor([1.0, 1.0], device=device)

    steps = range(n_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="explore", unit="step", leave=False)
    for t in steps:
        actions = torch.as_tensor(policy.act(situations, sim)).to(device=device, dtype=torch.float32)
        if tuple(actions.shape) != (n_envs, n_robots, 2):
            raise ValueError(
                f"policy.act must return actions (E, R, 2) = {(n_envs, n_robots, 2)}, got {tuple(actions.shape)}"
            )
        actions = torch.clamp(actions, low, high)
        result = sim.step(actions)
        next_situations = torch.as_tensor(result.situations).to(device=device, dtype=torch.float32)
        buffer_situations[t] = situations[..., :dim]
        buffer_actions[t] = actions
        buffer_next[t] = next_situations[..., :dim]
        # The team reward goes to every robot of the team (DESIGN.md section 3).
        buffer_utilities[t] = torch.as_tensor(result.reward).to(device)[:, None].to(torch.int8)
        buffer_counts[t] = torch.as_tensor(result.count).to(device)[:, None].to(torch.int16)
        situations = next_situations

    n = n_steps * n_envs * n_robots
    return LazyMemory(
        situations=buffer_situations.reshape(n, dim),
        actions=buffer_actions.reshape(n, 2),
        next_situations=buffer_next.reshape(n, dim),
        utilities=buffer_utilities.reshape(n),
        counts=buffer_counts.reshape(n),
        metadata=_exploration_metadata(sim, policy, n_steps, n_envs, n_robots, dim),
    )


def _exploration_metadata(sim, policy, n_steps: int, n_envs: int, n_robots: int, dim: int) -> dict:
    def per_robot(value):
        if value is None:
            return None
        value = _jsonable(value)
        return value if isinstance(value, list) else [value] * n_robots

    def plain(value):
        # Per-env tensors (E,) whose values are all equal collapse to one number.
        value = _jsonable(value)
        if isinstance(value, list) and value and all(v == value[0] for v in value):
            return value[0]
        return value

    sim_config = None
    if callable(getattr(sim, "config", None)):
        try:
            sim_config = _jsonable(sim.config())
        except Exception:  # the config is informative only
            sim_config = None
    policy_config = getattr(policy, "config", None)
    if callable(policy_config):
        try:
            policy_config = policy_config()
        except Exception:
            policy_config = None
    policy_info = {"class": type(policy).__name__, "repr": repr(policy)}
    if isinstance(policy_config, Mapping):
        policy_info["config"] = _jsonable(policy_config)
    elif hasattr(policy, "p_change"):
        policy_info["config"] = {"p_change": _jsonable(policy.p_change)}
    n_sectors = getattr(sim, "n_sectors", None)
    return {
        "n_sectors": None if n_sectors is None else int(n_sectors),
        "situation_dim": dim,
        "sensor_range": per_robot(getattr(sim, "sensor_range", None)),
        "robot_max_speed": per_robot(getattr(sim, "robot_max_speed", None)),
        "exploration": {
            "n_steps": n_steps,
            "n_envs": int(getattr(sim, "n_envs", n_envs)),
            "n_robots": int(getattr(sim, "n_robots", n_robots)),
            "n_targets": _jsonable(getattr(sim, "n_targets", None)),
            "arena_radius": plain(getattr(sim, "arena_radius", None)),
            "static_targets": _jsonable(getattr(sim, "static_targets", None)),
            "seed": _jsonable(getattr(sim, "seed", None)),
            "policy": policy_info,
            "sim": sim_config,
        },
    }
