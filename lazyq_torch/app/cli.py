"""The command ``lazyq`` (:func:`main`): its own flags, then Hydra.

``--version`` answers without torch (:func:`version`), ``--quiet`` turns progress bars off,
``--help`` lists the config groups faster than Hydra alone (:func:`_group_listing_memo`); Hydra's
errors before any job are one line (:mod:`lazyq_torch.app.errors`), and a multirun with a failed
job exits with status 1 (:mod:`lazyq_torch.app.failed_jobs`).
"""

from __future__ import annotations

import contextlib
import sys
from typing import Any

import hydra

from lazyq_torch.app.errors import _hydra_errors_as_config_errors
from lazyq_torch.app.failed_jobs import _FAILED_JOBS
from lazyq_torch.app.job import _hydra_main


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
