"""The record of a finished job: ``done.json``, with the config's hash and every output file's
size and checksum, and :func:`completed`, which tells whether a directory holds one that is
still intact (a multirun skips such a job when it is run again). :func:`_write_json` writes it,
and a failed job's ``failed.json``, without following a link."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig

from lazyq_torch.app.job_dir import LOCK_NAME
from lazyq_torch.files import open_atomic


def config_hash(cfg: DictConfig) -> str:
    from lazyq_torch.experiments.common import config_yaml

    return hashlib.sha256(config_yaml(cfg).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


_NOT_OUTPUTS = {"done.json", "failed.json", "lazyq.log", "app.log", "lazyq_torch.log", LOCK_NAME}


def _is_output(rel: str) -> bool:
    return (
        not rel.startswith(".hydra/")
        and rel not in _NOT_OUTPUTS
        and not rel.endswith(".tmp")
        and ".lazyq-tmp-" not in rel
    )


def _file_states(out_dir: Path) -> dict[str, tuple[int, int, int, int]]:
    """(device, inode, size, mtime in ns) of every candidate output file of a job directory."""
    states = {}
    for path in out_dir.rglob("*"):
        rel = path.relative_to(out_dir).as_posix()
        if _is_output(rel) and path.is_file():
            info = path.stat()
            states[rel] = (info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns)
    return states


def _outputs(out_dir: Path, before: Optional[dict] = None) -> dict[str, dict]:
    """The output files of a job (relative path -> size and sha256), Hydra's own files excluded.

    With ``before`` (:func:`_file_states` taken when the run started), only the files this run
    wrote or replaced: a file left unchanged by an earlier, unfinished run is not this run's output.
    """
    files = {}
    for rel, state in sorted(_file_states(out_dir).items()):
        if before is None or before.get(rel) != state:
            files[rel] = {"bytes": state[2], "sha256": _file_digest(out_dir / rel)}
    return files


def completed(out_dir: Path, cfg: DictConfig) -> bool:
    """True when ``out_dir`` holds a finished job of this exact config with all its outputs intact."""
    try:
        done = json.loads((out_dir / "done.json").read_text())
    except (OSError, ValueError):
        return False
    if done.get("config_sha256") != config_hash(cfg) or not done.get("files"):
        return False
    for rel, info in done["files"].items():
        path = out_dir / rel
        if not path.is_file() or path.stat().st_size != info["bytes"] or _file_digest(path) != info["sha256"]:
            return False
    return True


def _write_json(path: Path, payload: dict) -> None:
    with open_atomic(path, fsync=True) as handle:  # following no link (lazyq_torch.files)
        json.dump(payload, handle, indent=2, default=str)
