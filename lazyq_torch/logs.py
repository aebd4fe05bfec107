"""Logging of a job: what the console shows and what ``<job dir>/lazyq.log`` keeps.

The app's Hydra job logging (``conf/hydra/job_logging/lazyq.yaml``) gives the root logger three
handlers: messages below WARNING to stdout and WARNING and above to stderr, both as the bare
message (the console shows what a ``print`` showed), and every record, with its time, logger and
level, to the job's log file. A record logged with ``extra={FILE_ONLY: True}`` (a failed job's
traceback) goes to the file only. Imports only the standard library.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from typing import Iterator, Optional, Union

FILE_ONLY = "lazyq_file_only"
"""Attribute of a log record (``log.error(..., extra={FILE_ONLY: True})``) that keeps it off the console."""


class ConsoleFilter(logging.Filter):
    """The console handlers' filter: drops the records meant for the log file only and, with
    ``below``, every record at or above that level (stdout takes what stderr does not).

    Args:
        below: a level name or number (``"WARNING"``), or None for no upper bound.
    """

    def __init__(self, below: Union[None, str, int] = None) -> None:
        super().__init__()
        if isinstance(below, str):
            level = logging.getLevelName(below.upper())
            if not isinstance(level, int):
                raise ValueError(f"below must be a logging level name or number, got {below!r}")
            below = level
        self.below: Optional[int] = below

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, FILE_ONLY, False):
            return False
        return self.below is None or record.levelno < self.below


class FileFormatter(logging.Formatter):
    """The log file's format (``[time][logger][level] - message``), with a message of several lines
    (a table) starting on a line of its own so that its columns stay aligned."""

    def formatMessage(self, record: logging.LogRecord) -> str:  # noqa: N802 (logging's name)
        if "\n" not in record.message:
            return super().formatMessage(record)
        message = record.message
        record.message = ""
        try:
            return super().formatMessage(record).rstrip() + "\n" + message
        finally:
            record.message = message


@contextlib.contextmanager
def warnings_to_log(logger: Optional[logging.Logger] = None) -> Iterator[None]:
    """Send the warnings shown inside the block to ``logger`` (default ``py.warnings``) at WARNING
    level, in the text ``warnings`` prints (``file:line: Category: message``), when that logger
    has a handler; otherwise leave them to :mod:`warnings`."""
    logger = logger or logging.getLogger("py.warnings")
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001 (warnings' signature)
        if file is not None or not logger.hasHandlers():
            previous(message, category, filename, lineno, file, line)
            return
        logger.warning(warnings.formatwarning(message, category, filename, lineno, line).rstrip("\n"))

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


__all__ = ["FILE_ONLY", "ConsoleFilter", "FileFormatter", "warnings_to_log"]
