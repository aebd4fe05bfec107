"""The two ways a checker of :mod:`lazyq_torch.testing` fails: an ``AssertionError`` naming the
scenario and what differed.

:func:`require` raises instead of an ``assert`` statement, so the checks also run under
``python -O``; :func:`raises_value_error` checks that bad input is refused with a ``ValueError``
whose message names what was wrong.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any


def require(condition: bool, message: str) -> None:
    if not condition:
        raise AssertionError(message)


def raises_value_error(scenario: str, action: Callable[[], Any], expected_words: Sequence[str] = ()) -> None:
    try:
        action()
    except ValueError as error:
        message = str(error).lower()
        missing = [word for word in expected_words if word.lower() not in message]
        require(not missing, f"[{scenario}] the ValueError message should mention {missing}: {error!s}")
        return
    except Exception as error:
        raise AssertionError(f"[{scenario}] expected ValueError, got {type(error).__name__}: {error}") from error
    raise AssertionError(f"[{scenario}] expected ValueError, nothing was raised")
