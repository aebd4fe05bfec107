"""Where the app's configs are, and the resolver they use.

The configs are the repository's ``conf/`` folder, installed as the package ``lazyq_torch.conf``
(Hydra reads it as ``pkg://lazyq_torch.conf``); a checkout that is not installed reads its
``conf/`` folder. ``${range:start,stop[,step]}`` in a config is ``list(range(start, stop, step))``;
``${lazyq_job_dirname:...}`` is :func:`job_dirname` (a multirun job's directory name).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from omegaconf import OmegaConf


def job_dirname(override_dirname: object) -> str:
    """A multirun job's directory name: Hydra's override dirname with ``%`` and ``/`` percent-encoded,
    so every job directory is one name directly in its sweep directory, whatever the values
    (``+zz=../../victim`` cannot lead out of it, ``a=x`` and ``a=x/y`` cannot nest one job in another)."""
    return str(override_dirname).replace("%", "%25").replace("/", "%2F")


OmegaConf.register_new_resolver("range", lambda start, stop, step=1: list(range(start, stop, step)), replace=True)
OmegaConf.register_new_resolver("lazyq_job_dirname", job_dirname, replace=True)

CONFIG_PACKAGE = "lazyq_torch.conf"
"""The app's configs: the repository's ``conf/`` folder, installed as this package."""


def _config_location() -> tuple[str, str]:
    """(Hydra's config path, the folder on disk): the installed package ``lazyq_torch.conf``
    (the repository's ``conf/`` in an editable install, site-packages in a wheel), or, when the
    package runs from a checkout that is not installed (``PYTHONPATH=.``), its ``conf/`` folder."""
    try:
        return f"pkg://{CONFIG_PACKAGE}", str(Path(importlib.import_module(CONFIG_PACKAGE).__file__).resolve().parent)
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parent.parent.parent / "conf"
        return str(checkout), str(checkout)


CONFIG_PATH, CONFIG_DIR = _config_location()
"""Hydra's config path (``pkg://lazyq_torch.conf``, or a checkout's folder) and the folder on disk."""
