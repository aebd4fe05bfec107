"""One job of the app: :func:`run_job` (validate, build, run, write every output, record
completion) and the task Hydra calls for each job (the job directory checked and locked, a
failure recorded in ``failed.json`` so that a multirun's other jobs run on).

The job's output (tables, warnings, errors) goes through :mod:`logging`, so Hydra's job logging
writes it to the console and to ``<job dir>/lazyq.log``. Torch and the engine are imported when a
job runs, not with this module.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Optional

import hydra
from omegaconf import DictConfig

from lazyq_torch.app.configs import CONFIG_PATH
from lazyq_torch.app.errors import job_started
from lazyq_torch.app.hparams import flat_hparams
from lazyq_torch.app.job_dir import (
    UnsafeJobDirectory,
    _hydra_runtime,
    _remove_old_tree,
    _sweep_dir,
    check_job_directory,
    job_lock,
)
from lazyq_torch.app.outputs import _file_states, _outputs, _write_json, completed, config_hash
from lazyq_torch.logs import FILE_ONLY

log = logging.getLogger(__package__)  # "lazyq_torch.app": the name the job's log lines carry


def _progress(setting: Any) -> bool:
    if setting == "auto":
        return sys.stderr.isatty() and not os.environ.get("CI")
    return bool(setting)


def derived_seed(base_seed: int, overrides: list[str]) -> int:
    """Seed of a multirun job: a hash of the base seed and the job's own overrides.

    Jobs that differ in any parameter get different, reproducible seeds; re-running the same
    command gives every job the seed it had. ``seed`` itself is part of the parameters when swept.
    """
    text = "\n".join([str(base_seed), *sorted(o for o in overrides if not o.startswith("hydra"))])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def run_job(cfg: DictConfig, out_dir: Optional[Path] = None) -> dict:
    """Run one job of the app; ``out_dir`` defaults to Hydra's job output directory.

    In a multirun, a job whose directory already holds a complete result of the same config
    (``done.json`` with matching config hash and every output file's checksum) is skipped:
    re-running a killed sweep redoes only the unfinished jobs. A single run always runs.
    ``done.json`` lists the files this run wrote. The app runs each multirun job under
    :func:`job_lock`, so two sweeps into one directory run every job once.
    """
    import torch

    from lazyq_torch.config import validate
    from lazyq_torch.experiments.common import Context, config_yaml

    hydra_dir, overrides, multirun = _hydra_runtime()
    validate(cfg)
    # FAISS announces each instruction set it tries at INFO level; keep job logs readable.
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)
    out_dir = Path(out_dir if out_dir is not None else (hydra_dir or "."))
    out_dir.mkdir(parents=True, exist_ok=True)
    base_seed = int(cfg.seed)
    if multirun and cfg.get("derive_seed", True):
        cfg.seed = derived_seed(base_seed, overrides)
    if multirun and completed(out_dir, cfg):
        log.info(f"lazyq: {out_dir} is complete (checksums match); skipping")
        return json.loads((out_dir / "done.json").read_text())
    for stale in ("done.json", "failed.json"):
        (out_dir / stale).unlink(missing_ok=True)  # a link is removed, never its target
    _remove_old_tree(out_dir / "tensorboard")  # a redone job must not append to old events
    before = _file_states(out_dir)  # files of an earlier, unfinished run are not this run's outputs

    if cfg.get("n_threads"):
        torch.set_num_threads(int(cfg.n_threads))
        try:
            import faiss

            faiss.omp_set_num_threads(int(cfg.n_threads))
        except ImportError:  # pragma: no cover
            pass
    writer = None
    if cfg.get("tensorboard", True):
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(out_dir / "tensorboard"))
        writer.add_text("config", "```yaml\n" + config_yaml(cfg) + "\n```")
    ctx = Context(
        cfg=cfg, out_dir=out_dir, device=torch.device(cfg.device), progress=_progress(cfg.progress), writer=writer
    )
    runner = hydra.utils.get_method(cfg.experiment.runner)
    start = time.perf_counter()
    result = runner(ctx)
    seconds = time.perf_counter() - start
    if writer is not None:
        metrics = {f"hparam/{k}": float(v) for k, v in sorted(ctx.metrics.items())}
        writer.add_hparams(flat_hparams(cfg, base_seed, overrides), metrics, run_name=".")
        writer.add_scalar("charts/job_seconds", seconds, 0)
        writer.close()
    done = {
        "experiment": cfg.experiment.name,
        "seconds": seconds,
        "metrics": ctx.metrics,
        "base_seed": base_seed,
        "seed": int(cfg.seed),
        "overrides": overrides,
        "config_sha256": config_hash(cfg),
        "files": _outputs(out_dir, before),
    }
    _write_json(out_dir / "done.json", done)
    ctx.log(f"outputs in {out_dir} ({seconds:.1f} s)")
    return result


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def _hydra_main(cfg: DictConfig) -> Optional[float]:
    from lazyq_torch.config import ConfigError
    from lazyq_torch.logs import warnings_to_log
    from lazyq_torch.memory import MemoryFileError

    job_started()
    out_dir, overrides, multirun = _hydra_runtime()
    if multirun:  # before anything is deleted or written
        try:
            check_job_directory(out_dir, _sweep_dir() or out_dir.parent)
        except UnsafeJobDirectory as err:
            print(f"lazyq: {err}", file=sys.stderr)
            sys.exit(2)
    # One runner per multirun job: the lock covers the run and its done.json or failed.json.
    with contextlib.ExitStack() as lock:
        try:
            if multirun:
                lock.enter_context(job_lock(out_dir))
        except UnsafeJobDirectory as err:  # another user's link in the job directory: the siblings run on
            print(f"lazyq: {err}", file=sys.stderr)
            return None
        lock.enter_context(warnings_to_log())
        try:
            run_job(cfg)
        except (ConfigError, MemoryFileError) as err:
            # A memory file named by memory.path that turns out bad while loading is a bad value too.
            log.error(f"lazyq: config error: {err}")
            if not multirun:
                sys.exit(2)
            _write_json(out_dir / "failed.json", {"error": f"config error: {err}", "overrides": overrides})
        except Exception as err:  # a failed sweep job records why and lets its siblings run
            if not multirun:
                # Hydra prints the traceback on the console; the job's log file keeps it too.
                log.error(f"lazyq: job {out_dir} failed", exc_info=True, extra={FILE_ONLY: True})
                raise
            log.error(f"lazyq: job {out_dir} failed: {type(err).__name__}: {err}")
            log.error(traceback.format_exc().rstrip(), extra={FILE_ONLY: True})
            _write_json(
                out_dir / "failed.json",
                {"error": f"{type(err).__name__}: {err}", "overrides": overrides, "traceback": traceback.format_exc()},
            )
    return None
