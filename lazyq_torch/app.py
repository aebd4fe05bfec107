"""The Hydra app: ``lazyq`` and ``python -m lazyq_torch`` (docs/design.md §7).

One job = one experiment: validate the config, build the components, run, write every output
(CSV, PNG, TensorBoard events) under the job directory, and record completion. The job's output
(tables, warnings, errors) goes through :mod:`logging`, so Hydra's job logging writes it to the
console and to ``<job dir>/lazyq.log``. This module imports neither torch nor the engine at import
time: ``lazyq --help``, ``--version`` and shell completion answer without them.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import logging
import os
import sys
import shutil
import stat
import time
import traceback
from pathlib import Path
from typing import Any, Optional, Sequence

import hydra
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.files import open_atomic
from lazyq_torch.logs import FILE_ONLY

log = logging.getLogger(__name__)

OmegaConf.register_new_resolver("range", lambda start, stop, step=1: list(range(start, stop, step)), replace=True)

CONFIG_PACKAGE = "lazyq_torch.conf"
"""The app's configs: the repository's ``conf/`` folder, installed as this package."""


def _config_location() -> tuple[str, str]:
    """(Hydra's config path, the folder on disk): the installed package ``lazyq_torch.conf``
    (the repository's ``conf/`` in an editable install, site-packages in a wheel), or, when the
    package runs from a checkout that is not installed (``PYTHONPATH=.``), its ``conf/`` folder."""
    try:
        return f"pkg://{CONFIG_PACKAGE}", str(Path(importlib.import_module(CONFIG_PACKAGE).__file__).resolve().parent)
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parent.parent / "conf"
        return str(checkout), str(checkout)


CONFIG_PATH, CONFIG_DIR = _config_location()
"""Hydra's config path (``pkg://lazyq_torch.conf``, or a checkout's folder) and the folder on disk."""


def _progress(setting: Any) -> bool:
    if setting == "auto":
        return sys.stderr.isatty() and not os.environ.get("CI")
    return bool(setting)


_UNION_GROUPS = ("sim", "matcher", "aggregator", "policy", "memory")


def _flatten(node: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            if key not in ("_target_", "_partial_"):
                _flatten(value, f"{prefix}{key}.", out)
    elif isinstance(node, (bool, int, float, str)):
        out[prefix[:-1]] = node
    elif node is None:
        out[prefix[:-1]] = "null"
    else:
        out[prefix[:-1]] = str(node)


def _group_keys(group: str) -> set[str]:
    """Every hparam key any option of a config group can have (e.g. nlist only for faiss_ivf)."""
    keys: set[str] = set()
    for path in sorted((Path(CONFIG_DIR) / group).glob("*.yaml")):
        flat: dict[str, Any] = {}
        _flatten(OmegaConf.to_container(OmegaConf.load(path), resolve=False), f"{group}.", flat)
        keys.update(flat)
    return keys


def flat_hparams(cfg: DictConfig, base_seed: Optional[int] = None, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The hyper-parameters of a job for TensorBoard's HPARAMS view.

    TensorBoard shows the jobs of a sweep side by side only when they share one key set, so the
    keys are the job's whole config tree plus, for the groups that a sweep typically varies
    (sim, matcher, aggregator, policy, memory), the fields of every option of the group, with
    "n/a" where this job's option has no such field. Lists become strings. ``seed`` is the seed
    the job ran with (in a multirun, derived from the base seed and the overrides); beside it,
    ``base_seed`` (the swept or given ``seed``) and one ``override.<key>`` per command-line
    override of the job (``override.seed`` = 0, 1, 2 for ``seed=0,1,2``).
    """
    from hydra.core.hydra_config import HydraConfig

    out: dict[str, Any] = {}
    _flatten(OmegaConf.to_container(cfg, resolve=True), "", out)
    if base_seed is not None:
        out["base_seed"] = int(base_seed)
    for override in overrides:
        key, sep, value = str(override).partition("=")
        if sep and not key.lstrip("+~").startswith("hydra"):
            out[f"override.{key.lstrip('+~')}"] = value
    for group in _UNION_GROUPS:
        for key in _group_keys(group):
            out.setdefault(key, "n/a")
    try:
        for group, choice in HydraConfig.get().runtime.choices.items():
            if not group.startswith("hydra"):
                out[f"choice.{group}"] = str(choice)
    except ValueError:  # outside a Hydra job (tests calling run_job directly)
        pass
    return dict(sorted(out.items()))


def _hydra_runtime() -> tuple[Optional[Path], list[str], bool]:
    """(job output dir, task overrides, is multirun) of the current Hydra job, or (None, [], False)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hydra_cfg = HydraConfig.get()
    except (ImportError, ValueError):
        return None, [], False
    return (Path(hydra_cfg.runtime.output_dir), list(hydra_cfg.overrides.task), hydra_cfg.mode == RunMode.MULTIRUN)


def derived_seed(base_seed: int, overrides: list[str]) -> int:
    """Seed of a multirun job: a hash of the base seed and the job's own overrides.

    Jobs that differ in any parameter get different, reproducible seeds; re-running the same
    command gives every job the seed it had. ``seed`` itself is part of the parameters when swept.
    """
    text = "\n".join([str(base_seed), *sorted(o for o in overrides if not o.startswith("hydra"))])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def config_hash(cfg: DictConfig) -> str:
    from lazyq_torch.experiments.common import config_yaml

    return hashlib.sha256(config_yaml(cfg).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


LOCK_NAME = ".lazyq.lock"
"""The job lock's file in a job directory (see :func:`job_lock`)."""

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


class UnsafeJobDirectory(RuntimeError):
    """A job directory the app must not write into: outside its sweep directory, a link, or
    holding another user's link where the job lock goes (see :func:`check_job_directory`)."""


def check_job_directory(out_dir: Path, sweep_dir: Path) -> None:
    """Raise :class:`UnsafeJobDirectory` unless ``out_dir`` lies inside ``sweep_dir`` (or is it: a
    multirun without overrides), as written (``..`` resolved) and on disk (links resolved), and
    is not itself a link.

    A job's directory is ``<sweep dir>/<its overrides>``, so an override value with ``..``
    (``+zz=../../../../victim``) would put it, and the deletion of its old outputs, elsewhere.
    """
    job, sweep = os.path.abspath(out_dir), os.path.abspath(sweep_dir)
    real_job, real_sweep = os.path.realpath(job), os.path.realpath(sweep)
    for inner, outer in ((job, sweep), (real_job, real_sweep)):
        if os.path.commonpath([inner, outer]) != outer:
            raise UnsafeJobDirectory(
                f"job directory {out_dir} is not inside its sweep directory {sweep_dir} "
                f"(an override value with '..', or a link?): not running it"
            )
    if os.path.islink(job):
        raise UnsafeJobDirectory(f"job directory {out_dir} is a symbolic link: not running it")


def _sweep_dir() -> Optional[Path]:
    """The current multirun's sweep directory (``hydra.sweep.dir``), or None outside one."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(str(HydraConfig.get().sweep.dir))
    except (ImportError, ValueError):
        return None


def _remove_old_tree(path: Path) -> None:
    """Remove the directory ``path`` of old outputs and all it holds, following no link out of it
    (a link of that name is removed, not its target)."""
    if os.path.islink(path) or (os.path.lexists(path) and not os.path.isdir(path)):
        path.unlink()
    else:
        shutil.rmtree(path, ignore_errors=True)  # never follows a link inside (rmtree.avoids_symlink_attacks)


@contextlib.contextmanager
def job_lock(out_dir: Path):
    """Hold an exclusive OS lock (``fcntl.flock``) on ``<out_dir>/.lazyq.lock`` for one runner.

    A second runner of the same job directory prints one line saying which process holds it and
    waits; the kernel releases the lock when its holder exits or dies, so a killed runner never
    leaves the job locked. The holder's pid is written into the file (for that line only).
    The lock is opened without following a link (``O_NOFOLLOW``) and must be a regular file with
    one name (no hard link to another file), else :class:`UnsafeJobDirectory`: nothing outside
    the job directory is ever written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): run unlocked, and say so
        print(f"lazyq: no fcntl on this platform: {out_dir} is run without a job lock", file=sys.stderr, flush=True)
        yield
        return
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    try:
        handle = os.open(out_dir / LOCK_NAME, flags | getattr(os, "O_NONBLOCK", 0), 0o644)
    except OSError as error:
        why = "is a symbolic link" if os.path.islink(out_dir / LOCK_NAME) else f"cannot be opened ({error.strerror})"
        raise UnsafeJobDirectory(f"{out_dir / LOCK_NAME} {why}: not running the job") from None
    info = os.fstat(handle)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(handle)
        raise UnsafeJobDirectory(
            f"{out_dir / LOCK_NAME} is not a regular file of one name (a hard link to "
            f"another file?): not running the job"
        )
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(handle, 32, 0).decode(errors="replace").strip()
            who = f"process {holder}" if holder.isdigit() else "another process"
            print(
                f"lazyq: {out_dir} is being run by another runner ({who} holds {LOCK_NAME}); waiting for it to finish",
                flush=True,
            )
            fcntl.flock(handle, fcntl.LOCK_EX)
        os.ftruncate(handle, 0)
        os.pwrite(handle, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(handle)  # releases the lock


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

    global _job_started
    _job_started = True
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


_FAILED_JOBS: list[tuple[Path, str]] = []
"""(job directory, error) of every job that failed in this process's multirun (see :class:`FailedJobs`)."""


def _failure_states(sweep_dir: Path) -> dict[Path, tuple[int, int, int]]:
    """(inode, size, mtime in ns) of every ``failed.json`` under a sweep directory."""
    states = {}
    for path in Path(sweep_dir).rglob("failed.json"):
        with contextlib.suppress(OSError):
            info = path.stat()
            states[path] = (info.st_ino, info.st_size, info.st_mtime_ns)
    return states


class FailedJobs(Callback):
    """Hydra callback (``hydra.callbacks.failed_jobs``) that makes a multirun with a failed job fail.

    A failed job of a multirun writes ``failed.json`` and returns, so that its siblings run (with
    every launcher: in this process, joblib workers, SLURM, Ray). When the multirun ends, in the
    process that launched it, every ``failed.json`` under the sweep directory that this multirun
    wrote (new, or rewritten, since it started) is a failed job: one line each on stderr (its
    directory and error), and :func:`main` exits with status 1.
    """

    def __init__(self) -> None:
        self._before: dict[Path, tuple[int, int, int]] = {}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _FAILED_JOBS.clear()
        self._before = _failure_states(Path(config.hydra.sweep.dir))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        for path, state in sorted(_failure_states(sweep_dir).items()):
            if self._before.get(path) == state:
                continue  # a failure of an earlier multirun, of a job this one did not run
            try:
                error = str(json.loads(path.read_text()).get("error", "unknown error"))
            except (OSError, ValueError) as err:
                error = f"unreadable failed.json ({err})"
            _FAILED_JOBS.append((path.parent, error.splitlines()[0] if error else "unknown error"))
        if _FAILED_JOBS:
            noun = "job" if len(_FAILED_JOBS) == 1 else "jobs"
            print(
                f"lazyq: {len(_FAILED_JOBS)} {noun} of this multirun failed (failed.json in each holds the "
                f"error, lazyq.log the traceback):",
                file=sys.stderr,
            )
            for job_dir, error in _FAILED_JOBS:
                print(f"lazyq: failed: {job_dir}: {error}", file=sys.stderr)
            sys.stderr.flush()


def version() -> str:
    """``lazyq_torch X.Y.Z (torch A.B, Hydra C.D, Python E.F.G)``, read without importing torch."""
    import platform
    from importlib import metadata

    from lazyq_torch import __version__

    def installed(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "not installed"

    return (
        f"lazyq_torch {__version__} (torch {installed('torch')}, Hydra {hydra.__version__}, "
        f"Python {platform.python_version()})"
    )


@contextlib.contextmanager
def _group_listing_memo():
    """Within the block, Hydra's config loader reuses one config repository per (config name,
    overrides) instead of deep-copying its repository for each config group it lists: ``--help``
    lists every group (about 80), which otherwise takes most of its time. The listing is the same.
    Without the (private) method, in another Hydra version, nothing changes."""
    try:
        from hydra._internal.config_loader_impl import ConfigLoaderImpl

        original = ConfigLoaderImpl._parse_overrides_and_create_caching_repo
    except (ImportError, AttributeError):
        yield
        return
    memo: dict[tuple, Any] = {}

    def memoized(self, config_name, overrides):  # noqa: ANN001 (Hydra's signature)
        key = (id(self), config_name, tuple(overrides))
        if key not in memo:
            memo[key] = original(self, config_name, overrides)
        return memo[key]

    ConfigLoaderImpl._parse_overrides_and_create_caching_repo = memoized
    try:
        yield
    finally:
        ConfigLoaderImpl._parse_overrides_and_create_caching_repo = original


def one_line(err: BaseException) -> str:
    """An error message (and its cause's, as Hydra prints them) as one line: an indented list under
    a line ending in ``:`` becomes a comma-separated list, the other lines are joined by ``; ``."""
    text = str(err)
    if err.__cause__ is not None and str(err.__cause__) not in text:
        text += "\n" + str(err.__cause__)
    parts: list[str] = []
    listing = False
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if listing and raw[:1].isspace():
            parts[-1] += (" " if parts[-1].endswith(":") else ", ") + line
            continue
        if line.startswith("Config search path:"):  # Hydra's list of where it looked: not the error
            break
        listing = line.endswith(":")
        parts.append(line)
    return "; ".join(part.rstrip(".") if i < len(parts) - 1 else part for i, part in enumerate(parts))


_job_started = False
"""Set when Hydra has composed a job's config and calls the app (errors after that are the job's)."""


@contextlib.contextmanager
def _hydra_errors_as_config_errors():
    """Hydra's own errors before any job (an unknown group option, bad override syntax, a key that
    is not in the config, a missing config file): ``lazyq: config error: <one line>``, exit code 2.

    Hydra reports them through ``hydra._internal.utils.run_and_report`` (a traceback-like text of
    4 to 22 lines, exit code 1); this wraps that function for the duration of :func:`main`.
    ``HYDRA_FULL_ERROR=1`` keeps Hydra's full report.
    """
    try:
        from hydra._internal import utils as hydra_internal
        from hydra.errors import HydraException
        from omegaconf.errors import OmegaConfBaseException
    except ImportError:  # pragma: no cover - another Hydra layout: its own report
        yield
        return
    original = getattr(hydra_internal, "run_and_report", None)
    if original is None or os.environ.get("HYDRA_FULL_ERROR") == "1":
        yield
        return

    def run_and_report(func):
        def guarded():
            try:
                return func()
            except (HydraException, OmegaConfBaseException) as err:
                if _job_started:
                    raise
                print(f"lazyq: config error: {one_line(err)}", file=sys.stderr, flush=True)
                sys.exit(2)

        return original(guarded)

    hydra_internal.run_and_report = run_and_report
    try:
        yield
    finally:
        hydra_internal.run_and_report = original


def main() -> None:
    """Console entry point (``lazyq``). ``--quiet`` (or ``-q``) turns progress bars off;
    ``--version`` prints lazyq_torch's version. A multirun in which a job failed exits with
    status 1 after every job ran (:class:`FailedJobs`)."""
    if "--version" in sys.argv[1:]:
        print(version())
        return
    for flag in ("--quiet", "-q"):
        if flag in sys.argv[1:]:
            sys.argv.remove(flag)
            sys.argv.append("progress=false")
    _FAILED_JOBS.clear()
    helping = any(flag in sys.argv[1:] for flag in ("--help", "-h", "--hydra-help"))
    with _hydra_errors_as_config_errors(), _group_listing_memo() if helping else contextlib.nullcontext():
        _hydra_main()
    if _FAILED_JOBS:
        sys.exit(1)


if __name__ == "__main__":
    main()
