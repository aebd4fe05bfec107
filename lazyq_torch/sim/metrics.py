"""The paper's objective measure (Parker's metric A, normalised): mean fraction of targets observed."""

from __future__ import annotations

import torch


def observed_fraction(observed: torch.Tensor) -> torch.Tensor:
    """Fraction of targets observed by at least one robot.

    Args:
        observed: (..., M) bool.

    Returns:
        (...) float32 in [0, 1]; 0 when there are no targets (M = 0).
    """
    if observed.shape[-1] == 0:
        return torch.zeros(observed.shape[:-1], device=observed.device)
    return observed.float().mean(-1)


def performance(observed_history: torch.Tensor) -> torch.Tensor:
    """Mean over steps 1..T and over targets of "observed by at least one robot".

    Args:
        observed_history: (T, E, M) bool, the observed flags of steps 1..T.

    Returns:
        (E,) float32 in [0, 1].
    """
    return observed_fraction(observed_history).mean(0)
