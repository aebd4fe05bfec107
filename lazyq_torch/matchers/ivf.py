"""What the two inverted-file matchers share: their sizes, capabilities and saved centroids
(docs/design.md §7.6)."""

from __future__ import annotations

import numbers
from typing import Any

from torch import Tensor

from lazyq_torch.matchers.base import INVERTED_LISTS_REASON, Matcher, MatcherCapabilities
from lazyq_torch.matchers.state import check_centroids


class InvertedFileMatcher(Matcher):
    """An approximate L1 index of ``nlist`` lists, ``nprobe`` of them scanned per query, trained
    lazily; a subclass sets :attr:`ENGINE` and implements :meth:`_trained`."""

    ENGINE = "custom"
    CONFIG = ("nlist", "nprobe", "min_points_per_list")
    """The constructor arguments that :meth:`state_config` saves."""
    IMMUTABLE_REASON = INVERTED_LISTS_REASON

    def _set_sizes(self, **sizes: tuple[Any, int]) -> None:
        """Set each ``name=(value, low)`` as an int; ``ValueError`` unless it is an integer >= ``low``."""
        for name, (value, low) in sizes.items():
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
            setattr(self, name, int(value))

    def _trained(self) -> tuple[int, int] | None:
        """(lists trained, lists a search scans); None before training."""
        raise NotImplementedError

    @property
    def effective_nlist(self) -> int | None:
        """The number of lists the index was trained with; None before training."""
        trained = self._trained()
        return None if trained is None else trained[0]

    @property
    def effective_nprobe(self) -> int | None:
        """The number of lists a search scans; None before training."""
        trained = self._trained()
        return None if trained is None else trained[1]

    @property
    def capabilities(self) -> MatcherCapabilities:
        """Approximate L1 on CPU, never delegated (its lists are what is searched), immutable."""
        return MatcherCapabilities(exact=False, metric="l1", engine=self.ENGINE, device="cpu", delegate=False)

    def state_config(self) -> dict:
        return {**super().state_config(), **{name: getattr(self, name) for name in self.CONFIG}}

    def check_extra_state(self, extra: dict[str, Tensor], keys: Tensor) -> None:
        check_centroids(self, extra, keys)

    def _describe(self) -> str:
        return f"nlist={self.nlist}, nprobe={self.nprobe}, "
