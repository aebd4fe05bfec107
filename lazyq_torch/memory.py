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

Memories are saved as safetensors files with a JSON metadata header and a sha256 checksum of
every tensor and of the metadata, and loaded without ever unpickling anything;
:meth:`LazyMemory.load` checks the header against the file's size before it reads any tensor and
every checksum before it builds a memory, so a damaged or foreign file is refused with a
:class:`MemoryFileError` naming the path and the reason, and never half-loaded.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import stat
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

import torch

from lazyq_torch.checks import all_finite

__all__ = ["LazyMemory", "MemoryFileError", "MemoryFileNotFoundError", "explore", "inspect_file",
           "remove_stale_temporaries", "FORMAT_NAME", "FORMAT_VERSION"]

FORMAT_NAME = "lazyq_torch.memory"
FORMAT_VERSION = "2"  # 2: a sha256 checksum of every tensor and of the metadata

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
        """Write the memory as a safetensors file, atomically and deterministically.

        The file is a plain safetensors file (any safetensors reader opens it) whose
        ``__metadata__`` holds the format name and version, the memory's metadata as JSON with
        sorted keys, and a sha256 checksum of every tensor (its name, dtype, shape and bytes) and
        of the metadata, so that :meth:`load` refuses a file whose bytes changed. The same memory
        always gives the same bytes.

        The bytes go to one temporary file of our own in the target's directory, named
        ``.<name>.lazyq-tmp-<pid>-<random>``, which is fsynced, then renamed over ``path``
        (``os.replace``) and the directory fsynced: an interrupted save leaves any previous file
        at ``path`` intact, and the temporary file is removed on any exception. A temporary file
        left by a save that was killed (its process is gone, or it is older than a day) is
        removed by the next save to the same path.
        """
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        name = os.path.basename(path)
        metadata_text = json.dumps(self.metadata, allow_nan=False, sort_keys=True)
        header, views = _encode(self._file_tensors(), metadata_text)
        remove_stale_temporaries(path)
        tmp_path = os.path.join(directory, f".{name}{_TMP_MARK}{os.getpid()}-{secrets.token_hex(6)}")
        handle = os.open(tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
        try:
            with os.fdopen(handle, "wb") as sink:
                sink.write(header)
                for view in views:
                    sink.write(view)
                sink.flush()
                os.fsync(sink.fileno())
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
    def load(cls, path: PathLike, device: Union[str, torch.device] = "cpu", *,
             allow_unverified: bool = False) -> "LazyMemory":
        """Read a memory saved by :meth:`save`; never unpickles anything.

        The path must be a regular file (a directory, FIFO, socket or device is refused before it
        is opened, and it is opened non-blocking). The 8-byte header length and the JSON header
        (at most 16 MiB) are read first and checked in full: format name and version, tensor
        names, dtypes and shapes, byte ranges contiguous, in the writer's order, matching
        dtype x shape and the file's size. Only then are the tensors read, each straight into
        its own buffer (a load takes about the file's size in memory), and every checksum
        verified; then the values (finite, utilities in {-1, 0, 1}, ...) are validated.

        Files of format version 1 (written before checksums) are refused unless
        ``allow_unverified=True``; re-save such a file once to upgrade it:
        ``LazyMemory.load(path, allow_unverified=True).save(path)``.

        Raises:
            MemoryFileNotFoundError: if ``path`` does not exist.
            MemoryFileError: a ``ValueError`` whose message contains the path and the reason, for an
                empty, truncated, corrupt (checksum mismatch), foreign, newer-version,
                inconsistent or non-regular file.
        """
        path_str = os.fspath(path)

        def fail(reason: str) -> MemoryFileError:
            return MemoryFileError(f"cannot load lazy memory {path_str!r}: {reason}")

        tensors, metadata_text = _read_memory_file(path_str, fail, allow_unverified)
        try:
            metadata = _loads_strict(metadata_text)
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


# ---------------------------------------------------------------------------------- file format
# Temporary files of a save: ".<name>.lazyq-tmp-<pid>-<random>" beside the target.
_TMP_MARK = ".lazyq-tmp-"
_STALE_SECONDS = 24 * 3600
# The data section holds the tensors in this order: by decreasing item size (so that every
# tensor is aligned to its item size), then by name, which is also the order safetensors uses.
_FILE_ORDER = ("actions", "next_situations", "situations", "counts", "utilities")
_CHECKSUM_PREFIX = "sha256_"
_VERIFIED_VERSION = "2"  # the first version with checksums
_UNVERIFIED_VERSIONS = ("1",)


def tensor_checksum(name: str, st_dtype: str, shape, data) -> str:
    """sha256 (hex) of a tensor as stored: ``name NUL dtype NUL shape-as-JSON NUL`` then its bytes."""
    digest = hashlib.sha256(f"{name}\0{st_dtype}\0{json.dumps(list(shape))}\0".encode())
    digest.update(data)
    return digest.hexdigest()


def metadata_checksum(format_name: str, format_version: str, metadata_text: str) -> str:
    """sha256 (hex) of ``format NUL format_version NUL metadata`` (the metadata JSON text, UTF-8)."""
    return hashlib.sha256(f"{format_name}\0{format_version}\0{metadata_text}".encode()).hexdigest()


def _byte_view(tensor: torch.Tensor) -> memoryview:
    """The bytes of a contiguous CPU tensor, without a copy (little-endian, as safetensors)."""
    return memoryview(tensor.numpy()).cast("B")


def _encode(tensors: dict[str, torch.Tensor], metadata_text: str) -> tuple[bytes, list[memoryview]]:
    """The 8-byte length and JSON header of a memory file, and the tensors' bytes in file order."""
    if sys.byteorder != "little":  # pragma: no cover
        raise OSError("lazy memory files are little-endian; this machine is not")
    known = {**_REQUIRED, **_OPTIONAL}
    entries: dict[str, dict] = {}
    checksums: dict[str, str] = {}
    views = []
    offset = 0
    for name in _FILE_ORDER:
        if name not in tensors:
            continue
        st_dtype = known[name][0]
        view = _byte_view(tensors[name])
        shape = [int(s) for s in tensors[name].shape]
        entries[name] = {"dtype": st_dtype, "shape": shape, "data_offsets": [offset, offset + view.nbytes]}
        checksums[_CHECKSUM_PREFIX + name] = tensor_checksum(name, st_dtype, shape, view)
        views.append(view)
        offset += view.nbytes
    checksums[_CHECKSUM_PREFIX + "metadata"] = metadata_checksum(FORMAT_NAME, FORMAT_VERSION, metadata_text)
    header_metadata = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": metadata_text,
                       **dict(sorted(checksums.items()))}
    text = json.dumps({"__metadata__": header_metadata, **entries}, separators=(",", ":"), allow_nan=False)
    encoded = text.encode("utf-8")
    encoded += b" " * (-len(encoded) % 8)  # the data section starts 8-byte aligned, as safetensors pads
    return struct.pack("<Q", len(encoded)) + encoded, views


def remove_stale_temporaries(path: PathLike) -> list[str]:
    """Remove the temporary files that killed saves to ``path`` left behind; return their paths.

    A temporary file ``.<name>.lazyq-tmp-<pid>-<random>`` is stale when process ``pid`` no
    longer exists on this machine or the file is older than a day; a live save's file is kept.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    prefix = f".{os.path.basename(path)}{_TMP_MARK}"
    removed = []
    try:
        names = os.listdir(directory)
    except OSError:
        return removed
    now = time.time()
    for entry in names:
        if not entry.startswith(prefix):
            continue
        pid_text, _, random_part = entry[len(prefix):].partition("-")
        if not pid_text.isdigit() or not random_part:
            continue
        candidate = os.path.join(directory, entry)
        try:
            info = os.lstat(candidate)
        except OSError:
            continue
        if not stat.S_ISREG(info.st_mode):
            continue
        if _process_alive(int(pid_text)) and now - info.st_mtime < _STALE_SECONDS:
            continue
        try:
            os.unlink(candidate)
            removed.append(candidate)
        except OSError:
            pass
    return removed


def _process_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True  # someone else's live process (or unknowable): keep its file
    return True


def _file_kind(mode: int) -> Optional[str]:
    """None for a regular file, else what it is."""
    if stat.S_ISREG(mode):
        return None
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def _read_exact(source, n: int, fail, what: str) -> bytes:
    chunks, remaining = [], n
    while remaining:
        chunk = source.read(remaining)
        if not chunk:
            raise fail(f"truncated file (the file ended while reading {what})")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def _read_into(source, view: memoryview, fail, what: str) -> None:
    position = 0
    while position < view.nbytes:
        count = source.readinto(view[position:])
        if not count:
            raise fail(f"truncated file (the file ended while reading {what})")
        position += count


def inspect_file(path: PathLike, allow_unverified: bool = False) -> dict:
    """Check a memory file's header as :meth:`LazyMemory.load` does, without reading its tensors.

    For a quick refusal before any work (the app's config validation): the file type, the
    header, the format and version, the tensors' names, dtypes, shapes and byte ranges against
    the file's size, and the metadata checksum. The tensors' checksums and values are only
    checked by :meth:`LazyMemory.load`.

    Returns:
        ``{"n_entries": N, "situation_dim": D, "format_version": str, "counts": bool}``.

    Raises:
        MemoryFileNotFoundError, MemoryFileError: as :meth:`LazyMemory.load`.
    """
    path_str = os.fspath(path)

    def fail(reason: str) -> MemoryFileError:
        return MemoryFileError(f"cannot load lazy memory {path_str!r}: {reason}")

    return _read_memory_file(path_str, fail, allow_unverified, header_only=True)


def _read_memory_file(path: str, fail, allow_unverified: bool, header_only: bool = False):
    """Open, check and read a memory file; return its tensors (CPU) and metadata JSON text."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise MemoryFileNotFoundError(f"cannot load lazy memory {path!r}: no such file") from None
    except OSError as exc:
        raise fail(f"cannot read the file ({exc.strerror or exc})") from None
    kind = _file_kind(info.st_mode)
    if kind is not None:  # never opened: a FIFO or a device could block or never end
        raise fail(f"cannot read {kind} as a memory file (a memory file is a regular file)")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        handle = os.open(path, flags)
    except FileNotFoundError:
        raise MemoryFileNotFoundError(f"cannot load lazy memory {path!r}: no such file") from None
    except OSError as exc:
        raise fail(f"cannot read the file ({exc.strerror or exc})") from None
    with os.fdopen(handle, "rb", buffering=0) as source:
        info = os.fstat(source.fileno())  # the path may have been replaced since the stat
        kind = _file_kind(info.st_mode)
        if kind is not None:
            raise fail(f"cannot read {kind} as a memory file (a memory file is a regular file)")
        return _read_checked(source, info.st_size, fail, allow_unverified, header_only)


def _read_checked(source, size: int, fail, allow_unverified: bool, header_only: bool = False):
    if size == 0:
        raise fail("empty file (0 bytes)")
    if size < 8:
        raise fail(f"truncated file ({size} bytes, no safetensors header length)")
    (header_len,) = struct.unpack("<Q", _read_exact(source, 8, fail, "the header length"))
    if header_len == 0 or header_len > _MAX_HEADER_BYTES:
        raise fail(f"corrupt header (header length {header_len})")
    if 8 + header_len > size:
        raise fail(f"truncated file (header of {header_len} bytes, file of {size} bytes)")
    raw = _read_exact(source, header_len, fail, "the header")
    try:
        header = _loads_strict(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise fail(f"corrupt header ({exc})") from None
    if not isinstance(header, dict):
        raise fail("corrupt header (not a JSON object)")
    layout, header_metadata = _check_header(header, size - 8 - header_len, fail, allow_unverified)
    if header_only:
        shapes = dict(layout)
        n, d = shapes["situations"]
        return {"n_entries": n, "situation_dim": d, "format_version": header_metadata["format_version"],
                "counts": "counts" in shapes}
    tensors = {}
    known = {**_REQUIRED, **_OPTIONAL}
    for name, shape in layout:  # in file order: the data section is read once, front to back
        st_dtype, torch_dtype, _ = known[name]
        tensor = torch.empty(shape, dtype=torch_dtype)
        view = _byte_view(tensor)
        _read_into(source, view, fail, f"tensor {name}")
        expected = header_metadata.get(_CHECKSUM_PREFIX + name)
        if expected is not None and tensor_checksum(name, st_dtype, shape, view) != expected:
            raise fail(f"checksum mismatch for tensor {name} (the file is corrupt)")
        tensors[name] = tensor
    if source.read(1):
        raise fail("corrupt file (it grew while it was read)")
    return tensors, header_metadata["metadata"]


def _check_header(header: dict, data_len: int, fail, allow_unverified: bool) -> tuple[list, dict]:
    """Validate a parsed safetensors header as a lazy memory file's.

    Returns:
        ([(tensor name, shape)] in file order, the ``__metadata__`` strings).
    """
    header_metadata = header.pop("__metadata__", None)
    if not isinstance(header_metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in header_metadata.items()
    ):
        raise fail(f"not a lazy memory file (no string metadata with format {FORMAT_NAME!r})")
    if header_metadata.get("format") != FORMAT_NAME:
        raise fail(f"not a lazy memory file (format {header_metadata.get('format')!r}, expected {FORMAT_NAME!r})")
    version = header_metadata.get("format_version")
    if version != FORMAT_VERSION and version not in _UNVERIFIED_VERSIONS:
        raise fail(f"unsupported format_version {version!r} (this version reads {FORMAT_VERSION!r})")
    if "metadata" not in header_metadata:
        raise fail("corrupt header (no metadata entry)")
    verified = version != "1"
    if not verified and not allow_unverified:
        raise fail(
            f"format_version {version!r} has no checksums, so its contents cannot be verified; if you trust "
            f"this file, re-save it once in format {FORMAT_VERSION!r}: "
            f"LazyMemory.load(path, allow_unverified=True).save(path)"
        )

    known = {**_REQUIRED, **_OPTIONAL}
    unknown = sorted(set(header) - set(known))
    if unknown:
        raise fail(f"unexpected tensors {unknown}")
    missing = sorted(set(_REQUIRED) - set(header))
    if missing:
        raise fail(f"missing tensors {missing}")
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
        ranges.append((offsets[0], offsets[1], _FILE_ORDER.index(name), name))
        shapes[name] = tuple(shape)
    position = 0
    for start, end, _, name in sorted(ranges):
        if start != position:
            raise fail(f"corrupt data offsets (tensor {name} starts at {start}, expected {position})")
        position = end
    if position != data_len:
        raise fail(f"corrupt file ({data_len - position} unexpected bytes after the tensor data)")
    order = [name for *_, name in sorted(ranges)]
    if verified and order != [name for name in _FILE_ORDER if name in shapes]:
        raise fail(f"corrupt data offsets (tensors stored in the order {order}, expected {list(_FILE_ORDER)})")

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

    if verified:
        expected_keys = {"format", "format_version", "metadata", _CHECKSUM_PREFIX + "metadata",
                         *(_CHECKSUM_PREFIX + name for name in shapes)}
        absent = sorted(expected_keys - set(header_metadata))
        if absent:
            raise fail(f"corrupt header (no checksum entries {absent})")
        extra = sorted(set(header_metadata) - expected_keys)
        if extra:
            raise fail(f"corrupt header (unexpected metadata entries {extra})")
        for key in expected_keys:
            if key.startswith(_CHECKSUM_PREFIX) and not _is_sha256_hex(header_metadata[key]):
                raise fail(f"corrupt header ({key} is not a sha256 hex digest)")
        if metadata_checksum(FORMAT_NAME, version, header_metadata["metadata"]) != header_metadata[
            _CHECKSUM_PREFIX + "metadata"
        ]:
            raise fail("checksum mismatch for the metadata (the file is corrupt)")
    else:
        extra = sorted(set(header_metadata) - {"format", "format_version", "metadata"})
        if extra:
            raise fail(f"corrupt header (unexpected metadata entries {extra} in a version-1 file)")
    layout = [(name, shapes[name]) for *_, name in sorted(ranges)]
    return layout, header_metadata


def _is_sha256_hex(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)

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
