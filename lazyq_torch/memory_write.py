"""Saving a memory file: atomic, deterministic, no temporary file left behind (docs/design.md §3.2).

The bytes are made by ``safetensors`` (the header's ``__metadata__`` then put in sorted order) and
written to a temporary file of our own beside the target, created exclusively, fsynced, and renamed
over the target; the temporary files of killed saves are removed by the next save.
"""

from __future__ import annotations

import json
import os
import secrets
import struct
import sys
from typing import Mapping

import safetensors.torch
import torch

from lazyq_torch.files import TMP_MARK, remove_stale_temporaries
from lazyq_torch.memory_file import (
    CHECKSUM_PREFIX,
    FILE_ORDER,
    FORMAT_NAME,
    FORMAT_VERSION,
    KNOWN,
    MAX_HEADER_BYTES,
    PathLike,
    metadata_checksum,
    tensor_bytes,
    tensor_checksum,
)

__all__ = ["remove_stale_temporaries", "write_memory_file"]

# Temporary files of a save: ".<name>.lazyq-tmp-<pid>-<random>" beside the target.


def write_memory_file(path: PathLike, tensors: Mapping[str, torch.Tensor], metadata_text: str) -> None:
    """Write a memory file atomically and deterministically (see :meth:`LazyMemory.save`).

    Args:
        path: the target; its directory receives the temporary file.
        tensors: CPU tensors by name, of the dtypes of the format.
        metadata_text: the metadata as JSON text (sorted keys).

    Raises:
        ValueError: if the metadata is too large for a header the reader accepts.
    """
    if sys.byteorder != "little":  # pragma: no cover
        raise OSError("lazy memory files are little-endian; this machine is not")
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    name = os.path.basename(path)
    header_metadata = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "metadata": metadata_text,
        CHECKSUM_PREFIX + "metadata": metadata_checksum(FORMAT_NAME, FORMAT_VERSION, metadata_text),
    }
    stored = {}
    for tensor_name in FILE_ORDER:
        if tensor_name in tensors:
            tensor = tensors[tensor_name].detach().cpu().contiguous()
            stored[tensor_name] = tensor
            header_metadata[CHECKSUM_PREFIX + tensor_name] = tensor_checksum(
                tensor_name, KNOWN[tensor_name][0], tensor.shape, tensor_bytes(tensor)
            )
    encoded = safetensors.torch.save(stored, metadata=header_metadata)
    header, data = _deterministic_header(encoded)
    if len(header) - 8 > MAX_HEADER_BYTES:
        raise ValueError(
            f"metadata is too large to save: the file's header would take {len(header) - 8} bytes, "
            f"more than the {MAX_HEADER_BYTES} a memory file may have"
        )
    remove_stale_temporaries(path)
    tmp_path = os.path.join(directory, f".{name}{TMP_MARK}{os.getpid()}-{secrets.token_hex(6)}")
    handle = os.open(tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
    try:
        with os.fdopen(handle, "wb") as sink:
            sink.write(header)
            sink.write(data)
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


def _deterministic_header(encoded: bytes) -> tuple[bytes, memoryview]:
    """safetensors' file with its ``__metadata__`` entries in sorted order (the library writes them
    in hash order, which changes from process to process); the same length, the same data."""
    (header_len,) = struct.unpack("<Q", encoded[:8])
    text = encoded[8 : 8 + header_len]
    parsed = json.loads(text)
    parsed["__metadata__"] = dict(sorted(parsed["__metadata__"].items()))
    ordered = {"__metadata__": parsed.pop("__metadata__"), **parsed}
    canonical = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if len(canonical) != len(text.rstrip(b" ")) or json.loads(canonical) != json.loads(text):
        raise RuntimeError("safetensors wrote a header that cannot be put in a deterministic order")
    canonical += b" " * (header_len - len(canonical))  # safetensors' padding to 8 bytes, kept
    return encoded[:8] + canonical, memoryview(encoded)[8 + header_len :]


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
