"""The Hydra app: ``lazyq`` and ``python -m lazyq_torch`` (docs/design.md §6).

One job = one experiment: validate the config, build the components, run, write every output
(CSV, PNG, TensorBoard events) under the job directory, and record completion. This package
imports neither torch nor the engine at import time: ``lazyq --help``, ``--version`` and shell
completion answer without them. One module per concern:

* :mod:`~lazyq_torch.app.cli`: the command (:func:`main`): ``--version``, ``--quiet``, ``--help``;
* :mod:`~lazyq_torch.app.job`: one job (:func:`run_job`) and the task Hydra calls for each job;
* :mod:`~lazyq_torch.app.configs`: where the configs are (``CONFIG_PATH``, ``CONFIG_DIR``);
* :mod:`~lazyq_torch.app.errors`: Hydra's errors before any job as one-line config errors;
* :mod:`~lazyq_torch.app.job_dir`: a job directory's safety and its lock (:func:`job_lock`);
* :mod:`~lazyq_torch.app.outputs`: ``done.json`` and whether a job is complete;
* :mod:`~lazyq_torch.app.failed_jobs`: the callback that makes a multirun with a failed job fail;
* :mod:`~lazyq_torch.app.hparams`: a job's hyper-parameters for TensorBoard.

Every name is imported from here (``lazyq_torch.app:main`` is the console script).
"""

from lazyq_torch.app.cli import main, version
from lazyq_torch.app.configs import CONFIG_DIR, CONFIG_PACKAGE, CONFIG_PATH
from lazyq_torch.app.errors import one_line
from lazyq_torch.app.failed_jobs import FailedJobs
from lazyq_torch.app.hparams import flat_hparams
from lazyq_torch.app.job import derived_seed, run_job
from lazyq_torch.app.job_dir import LOCK_NAME, UnsafeJobDirectory, check_job_directory, job_lock
from lazyq_torch.app.job_dir import _remove_old_tree as _remove_old_tree  # for tests of the job directory
from lazyq_torch.app.outputs import completed, config_hash

__all__ = [
    "main",
    "version",
    "run_job",
    "derived_seed",
    "CONFIG_PACKAGE",
    "CONFIG_PATH",
    "CONFIG_DIR",
    "one_line",
    "FailedJobs",
    "flat_hparams",
    "LOCK_NAME",
    "UnsafeJobDirectory",
    "check_job_directory",
    "job_lock",
    "completed",
    "config_hash",
]
