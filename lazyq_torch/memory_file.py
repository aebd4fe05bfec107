"""The lazy memory file format (docs/design.md §3.2): safetensors, with checksums, read without trust.

A memory file is a plain safetensors file, written and read by the ``safetensors`` library. Its
``__metadata__`` holds the format name and version, the memory's metadata as JSON text with
sorted keys, and a sha256 checksum of every tensor (its name, dtype, shape and bytes) and of the
metadata. The tensors are stored in safetensors' own order (by decreasing item size, then by
name), so the same memory always gives the same bytes.

Saving (atomic, deterministic) is :mod:`lazyq_torch.memory_write`. Reading trusts nothing: the
path must be a regular file (anything else is refused before it is opened), the 8-byte header
length and the header (at most 16 MiB) are read first and checked in full against the file's size,
then safetensors validates the header and reads each tensor into its own buffer (``pread``: a load
takes about the file's size in memory), and every checksum is verified before a memory is built.
Any failure is a :class:`MemoryFileError` that names the path and the reason; nothing is
half-loaded and nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
import struct
from typing import Any, Callable, Mapping, Optional, Union

import safetensors
import safetensors.torch
import torch

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_METADATA_DEPTH",
    "MemoryFileError",
    "MemoryFileNotFoundError",
    "inspect_file",
    "json_depth",
    "metadata_checksum",
    "read_memory_file",
    "tensor_checksum",
]

FORMAT_NAME = "lazyq_torch.memory"
FORMAT_VERSION = "2"  # 2: a sha256 checksum of every tensor and of the metadata

PathLike = Union[str, "os.PathLike[str]"]
Fail = Callable[[str], Exception]

# Tensor name -> (safetensors dtype string, torch dtype, number of dimensions).
REQUIRED = {
    "situations": ("F32", torch.float32, 2),
    "actions": ("F32", torch.float32, 2),
    "next_situations": ("F32", torch.float32, 2),
    "utilities": ("I8", torch.int8, 1),
}
OPTIONAL = {"counts": ("I16", torch.int16, 1)}
KNOWN = {**REQUIRED, **OPTIONAL}
_ITEMSIZE = {"F32": 4, "I8": 1, "I16": 2}
# A header longer than this is certainly not ours (ours are a few kB); the writer refuses to make one.
MAX_HEADER_BYTES = 16 * 1024 * 1024
# Dicts and lists nested deeper than this in a memory's metadata: refused by the constructor (so
# never written) and by the reader, far below the depth at which Python's JSON tools would recurse
# out of stack.
MAX_METADATA_DEPTH = 100
# The data section holds the tensors in this order: by decreasing item size (so that every tensor
# is aligned to its item size), then by name, which is the order safetensors writes.
FILE_ORDER = ("actions", "next_situations", "situations", "counts", "utilities")
CHECKSUM_PREFIX = "sha256_"
_UNVERIFIED_VERSIONS = ("1",)


class MemoryFileError(ValueError):
    """A memory file that cannot be loaded: the message names the path and the reason."""


class MemoryFileNotFoundError(MemoryFileError, FileNotFoundError):
    """The memory file does not exist (both a :class:`MemoryFileError` and a FileNotFoundError)."""


# ---------------------------------------------------------------------------------- JSON
def _json_strict_constant(name: str):
    raise ValueError(f"non-finite number {name} in JSON")


def _json_no_duplicates(pairs):
    result = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"duplicate JSON key {key!r}")
        result[key] = value
    return result


def loads_strict(text: str):
    """``json.loads`` that refuses NaN / Infinity and duplicate keys."""
    return json.loads(text, parse_constant=_json_strict_constant, object_pairs_hook=_json_no_duplicates)


def json_depth(value: Any, limit: int = MAX_METADATA_DEPTH) -> int:
    """How deep dicts and lists (tuples; tensors and arrays: one level per dimension) nest in ``value``.

    A scalar is 0 deep, ``{}`` 1, ``{"a": [1]}`` 2. Iterative, and it stops as soon as the depth
    exceeds ``limit`` (returning ``limit + 1``), so a dict that contains itself is merely too deep.
    """
    deepest = 0
    stack = [(value, 0)]
    while stack:
        item, depth = stack.pop()  # depth: the containers around item
        if isinstance(item, Mapping):
            children = list(item.values())
        elif isinstance(item, (list, tuple)):
            children = item
        else:
            if isinstance(item, torch.Tensor) or (hasattr(item, "ndim") and hasattr(item, "tolist")):
                deepest = max(deepest, depth + int(item.ndim))
            continue
        depth += 1
        deepest = max(deepest, depth)
        if deepest > limit:
            return limit + 1
        stack.extend((child, depth) for child in children)
    return min(deepest, limit + 1)


def jsonable(value: Any) -> Any:
    """Plain JSON values (tensors to lists, devices to strings, tuples to lists)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, torch.device):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and not isinstance(value, (str, bytes)):
        try:  # numpy scalars
            return value.item()
        except (TypeError, ValueError):
            pass
    return value


# ---------------------------------------------------------------------------------- checksums
def tensor_checksum(name: str, st_dtype: str, shape, data) -> str:
    """sha256 (hex) of a tensor as stored: ``name NUL dtype NUL shape-as-JSON NUL`` then its bytes."""
    digest = hashlib.sha256(f"{name}\0{st_dtype}\0{json.dumps(list(shape))}\0".encode())
    digest.update(data)
    return digest.hexdigest()


def metadata_checksum(format_name: str, format_version: str, metadata_text: str) -> str:
    """sha256 (hex) of ``format NUL format_version NUL metadata`` (the metadata JSON text, UTF-8)."""
    return hashlib.sha256(f"{format_name}\0{format_version}\0{metadata_text}".encode()).hexdigest()


def tensor_bytes(tensor: torch.Tensor):
    """The bytes of a contiguous CPU tensor (any shape, zero-size included), without a copy."""
    return tensor.contiguous().reshape(-1).view(torch.uint8).numpy()


def _is_sha256_hex(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


# ---------------------------------------------------------------------------------- reading
def _failer(path: str) -> Fail:
    def fail(reason: str) -> MemoryFileError:
        return MemoryFileError(f"cannot load lazy memory {path!r}: {reason}")

    return fail


def read_memory_file(path: PathLike, allow_unverified: bool = False) -> tuple[dict[str, torch.Tensor], dict]:
    """Open, check and read a memory file (see :meth:`LazyMemory.load`).

    Returns:
        (the tensors on the CPU by name, the metadata dict), every checksum verified.
    """
    path_str = os.fspath(path)
    fail = _failer(path_str)
    tensors, metadata_text = _read(path_str, fail, allow_unverified, header_only=False)
    try:
        metadata = loads_strict(metadata_text)
    except RecursionError:
        raise fail(f"corrupt metadata (dicts and lists nested more than {MAX_METADATA_DEPTH} levels deep)") from None
    except ValueError as exc:
        raise fail(f"corrupt metadata JSON ({exc})") from None
    if not isinstance(metadata, dict):
        raise fail("corrupt metadata: the metadata JSON is not an object")
    if json_depth(metadata) > MAX_METADATA_DEPTH:
        raise fail(f"corrupt metadata (dicts and lists nested more than {MAX_METADATA_DEPTH} levels deep)")
    n, d = tensors["situations"].shape
    for key, expected in (("n_entries", n), ("situation_dim", d)):
        if key in metadata and metadata[key] != expected:
            raise fail(f"inconsistent metadata: {key} = {metadata[key]!r} but the tensors give {expected}")
    return tensors, metadata


def inspect_file(path: PathLike, allow_unverified: bool = False) -> dict:
    """Check a memory file's header as :meth:`LazyMemory.load` does, without reading its tensors.

    For a quick refusal before any work (the app's config validation): the file type, the
    header (by safetensors and against the format), the format and version, the tensors' names,
    dtypes, shapes and byte ranges against the file's size, and the metadata checksum. The
    tensors' checksums and values are only checked by :meth:`LazyMemory.load`.

    Returns:
        ``{"n_entries": N, "situation_dim": D, "format_version": str, "counts": bool}``.

    Raises:
        MemoryFileNotFoundError, MemoryFileError: as :meth:`LazyMemory.load`.
    """
    path_str = os.fspath(path)
    return _read(path_str, _failer(path_str), allow_unverified, header_only=True)


def _file_kind(mode: int) -> Optional[str]:
    """None for a regular file, else what it is."""
    if stat.S_ISREG(mode):
        return None
    for test, what in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return what
    return "not a regular file"


def _read(path: str, fail: Fail, allow_unverified: bool, header_only: bool):
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise MemoryFileNotFoundError(f"cannot load lazy memory {path!r}: no such file") from None
    except OSError as exc:  # e.g. a symlink loop (ELOOP)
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
        result = _read_checked(source, path, info.st_size, fail, allow_unverified, header_only)
        after = os.fstat(source.fileno())
        if (after.st_size, after.st_mtime_ns) != (info.st_size, info.st_mtime_ns):
            raise fail("corrupt file (it changed while it was read)")
        return result


def _read_checked(source, path: str, size: int, fail: Fail, allow_unverified: bool, header_only: bool):
    if size == 0:
        raise fail("empty file (0 bytes)")
    if size < 8:
        raise fail(f"truncated file ({size} bytes, no safetensors header length)")
    (header_len,) = struct.unpack("<Q", _read_exact(source, 8, fail, "the header length"))
    if header_len == 0 or header_len > MAX_HEADER_BYTES:
        raise fail(f"corrupt header (header length {header_len})")
    if 8 + header_len > size:
        raise fail(f"truncated file (header of {header_len} bytes, file of {size} bytes)")
    raw = _read_exact(source, header_len, fail, "the header")
    try:
        header = loads_strict(raw.decode("utf-8"))
    except RecursionError:
        raise fail("corrupt header (JSON nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise fail(f"corrupt header ({exc})") from None
    if not isinstance(header, dict):
        raise fail("corrupt header (not a JSON object)")
    layout, header_metadata = _check_header(header, size - 8 - header_len, fail, allow_unverified)
    with _SafeOpen(source.fileno(), path, fail) as handle:
        # safetensors read the header again and validated it on its own: the two readings must agree
        if handle.metadata() != header_metadata or sorted(handle.keys()) != sorted(name for name, _ in layout):
            raise fail("corrupt file (it changed while it was read)")
        if header_only:
            shapes = dict(layout)
            n, d = shapes["situations"]
            return {
                "n_entries": n,
                "situation_dim": d,
                "format_version": header_metadata["format_version"],
                "counts": "counts" in shapes,
            }
        tensors = {}
        for name, shape in layout:
            st_dtype, torch_dtype, _ = KNOWN[name]
            try:
                tensor = handle.get_tensor(name)
            except (safetensors.SafetensorError, OSError, RuntimeError, ValueError) as exc:  # the file shrank
                raise fail(f"truncated file (safetensors could not read tensor {name}: {exc})") from None
            if tensor.dtype != torch_dtype or tuple(tensor.shape) != shape:
                raise fail("corrupt file (it changed while it was read)")
            expected = header_metadata.get(CHECKSUM_PREFIX + name)
            if expected is not None and tensor_checksum(name, st_dtype, shape, tensor_bytes(tensor)) != expected:
                raise fail(f"checksum mismatch for tensor {name} (the file is corrupt)")
            tensors[name] = tensor
    return tensors, header_metadata["metadata"]


class _SafeOpen:
    """``safetensors.safe_open`` of the very file already opened as ``fd`` (through
    ``/proc/self/fd`` where the platform has it), reading with ``pread`` (safetensors >= 0.8; no
    memory map: a file that shrinks while it is read is an error, not a SIGBUS); any refusal by
    safetensors becomes a :class:`MemoryFileError`."""

    def __init__(self, fd: int, path: str, fail: Fail):
        self.name = f"/proc/self/fd/{fd}" if os.path.isdir("/proc/self/fd") else path
        self.fail = fail
        self.handle = None

    def __enter__(self):
        try:
            self.handle = safetensors.safe_open(self.name, framework="pt", backend="pread")
            return self.handle.__enter__()
        except (safetensors.SafetensorError, OSError, ValueError) as exc:
            raise self.fail(f"corrupt file (safetensors: {exc})") from None

    def __exit__(self, *exc_info):
        return self.handle.__exit__(*exc_info)


def _check_header(header: dict, data_len: int, fail: Fail, allow_unverified: bool) -> tuple[list, dict]:
    """Validate a parsed safetensors header as a lazy memory file's, before any tensor is read.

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
    verified = version not in _UNVERIFIED_VERSIONS
    if not verified and not allow_unverified:
        raise fail(
            f"format_version {version!r} has no checksums, so its contents cannot be verified; if you trust "
            f"this file, re-save it once in format {FORMAT_VERSION!r}: "
            f"LazyMemory.load(path, allow_unverified=True).save(path)"
        )

    unknown = sorted(set(header) - set(KNOWN))
    if unknown:
        raise fail(f"unexpected tensors {unknown}")
    missing = sorted(set(REQUIRED) - set(header))
    if missing:
        raise fail(f"missing tensors {missing}")
    ranges = []
    shapes = {}
    for name, info in header.items():
        st_dtype, _, ndim = KNOWN[name]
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
        ranges.append((offsets[0], offsets[1], FILE_ORDER.index(name), name))
        shapes[name] = tuple(shape)
    position = 0
    for start, end, _, name in sorted(ranges):
        if start != position:
            raise fail(f"corrupt data offsets (tensor {name} starts at {start}, expected {position})")
        position = end
    if position != data_len:
        raise fail(f"corrupt file ({data_len - position} unexpected bytes after the tensor data)")
    order = [name for *_, name in sorted(ranges)]
    if verified and order != [name for name in FILE_ORDER if name in shapes]:
        raise fail(f"corrupt data offsets (tensors stored in the order {order}, expected {list(FILE_ORDER)})")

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
        expected_keys = {
            "format",
            "format_version",
            "metadata",
            CHECKSUM_PREFIX + "metadata",
            *(CHECKSUM_PREFIX + name for name in shapes),
        }
        absent = sorted(expected_keys - set(header_metadata))
        if absent:
            raise fail(f"corrupt header (no checksum entries {absent})")
        extra = sorted(set(header_metadata) - expected_keys)
        if extra:
            raise fail(f"corrupt header (unexpected metadata entries {extra})")
        for key in expected_keys:
            if key.startswith(CHECKSUM_PREFIX) and not _is_sha256_hex(header_metadata[key]):
                raise fail(f"corrupt header ({key} is not a sha256 hex digest)")
        if (
            metadata_checksum(FORMAT_NAME, version, header_metadata["metadata"])
            != header_metadata[CHECKSUM_PREFIX + "metadata"]
        ):
            raise fail("checksum mismatch for the metadata (the file is corrupt)")
    else:
        extra = sorted(set(header_metadata) - {"format", "format_version", "metadata"})
        if extra:
            raise fail(f"corrupt header (unexpected metadata entries {extra} in a version-1 file)")
    layout = [(name, shapes[name]) for *_, name in sorted(ranges)]
    return layout, header_metadata


def _read_exact(source, n: int, fail: Fail, what: str) -> bytes:
    chunks, remaining = [], n
    while remaining:
        chunk = source.read(remaining)
        if not chunk:
            raise fail(f"truncated file (the file ended while reading {what})")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)
