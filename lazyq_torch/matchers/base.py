"""The :class:`Matcher` interface: exact or approximate k-nearest-neighbour search (docs/design.md §7.1)."""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from lazyq_torch.checks import all_finite, check_fits
from lazyq_torch.matchers import kernel_ties, kernels
from lazyq_torch.matchers.inputs import ArrayLike, as_matrix, check_device_argument, check_ids, check_k, not_finite
from lazyq_torch.matchers.state import STATE_FORMAT, STATE_VERSION, check_centroids, load_state, state_error, state_of
from lazyq_torch.matchers.ties import (
    DEFAULT_MAX_BLOCK_BYTES,
    TieSeeds,
    check_tie_break,
    draw_tie_seeds,
    search_with_ties,
)

__all__ = [  # the input checks and the state helpers are also importable from here
    "STATE_FORMAT",
    "STATE_VERSION",
    "ArrayLike",
    "Matcher",
    "MatcherCapabilities",
    "as_matrix",
    "check_centroids",
    "check_device_argument",
    "check_ids",
    "check_k",
    "joined",
    "not_finite",
]


def joined(chunks: list[Tensor]) -> Tensor | None:
    """The tensors of ``chunks`` as one, concatenated in place on first use; None when there are none."""
    if not chunks:
        return None
    if len(chunks) > 1:
        chunks[:] = [torch.cat(chunks)]
    return chunks[0]


SMALL_SEARCH_WORK = 1 << 22
"""Below this many query-key-component terms (B N D) a search of packed keys is one compiled call."""

INVERTED_LISTS_REASON = (
    "its inverted lists are trained on the keys as added (rebuild it with reset() and add(), "
    "or use an exact matcher: cdist, kernel, faiss_flat or auto)"
)
"""The IVF matchers' ``IMMUTABLE_REASON``."""


@dataclasses.dataclass(frozen=True)
class MatcherCapabilities:
    """What a matcher's searches are; the lazy policy chooses its path from them (docs/design.md §7.2).

    Attributes:
        exact: the true k nearest keys (up to float rounding), ties by the matcher's rule; False for IVF.
        metric: ``"l1"`` (default), ``"l2"``, or ``"l<p>"`` for :class:`CdistMatcher` with another p.
        engine: what computes the distances: ``"kernel"``, ``"torch"``, ``"faiss"`` or ``"custom"``.
        device: where the searches run (``"cpu"``, ``"cuda"``, ...); None: the keys' device.
        delegate: a consumer may compute the searches with another exact engine of the same metric and tie rule.
        mutable: :meth:`Matcher.remove` and :meth:`Matcher.replace` work (else they raise ``NotImplementedError``).
    """

    exact: bool = False
    metric: str = "l1"
    engine: str = "custom"
    device: str | None = None
    delegate: bool = False
    mutable: bool = False


class Matcher(abc.ABC):
    """k-nearest-neighbour search over a database of keys (L1 by default, L2 where a matcher takes
    ``metric="l2"``); distances are true distances, never squared.

    A key's id is its row in the stored keys: :meth:`add` appends, :meth:`replace` overwrites in
    place, :meth:`remove` deletes and compacts as ``numpy.delete`` (ids stay ``0 .. ntotal - 1``).
    Ties are broken per query, uniformly at random from the matcher's generator seeded with
    ``seed`` (``tie_break="random"``), or to the lower index (docs/design.md §7.3).

    **Writing a backend.** Implement :meth:`add_keys`, :meth:`raw_search` and :meth:`clear_keys`;
    optionally :meth:`remove_keys`, :meth:`replace_keys`, :meth:`stored_keys` (then the state
    works), and :meth:`extra_state` / :meth:`check_extra_state` / :meth:`load_keys` where a backend
    keeps more than its keys. The base calls each hook only with the validated inputs its docstring
    states, and keeps ``ntotal``, ``dim``, padding, devices and ties. Override :attr:`capabilities`
    (the default is the most cautious) and extend :meth:`state_config` with every setting that
    changes results. ``_add``, ``_search_raw`` and ``_reset`` are aliases of the three hooks.

    Args:
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the matcher's CPU ``torch.Generator`` used for random tie-breaking.

    Attributes:
        max_block_bytes: memory budget of one block of candidates while resolving ties.
    """

    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES

    IMMUTABLE_REASON = "it does not implement remove_keys / replace_keys"
    """Why :meth:`remove` and :meth:`replace` are refused when the backend does not implement them."""

    _HOOK_ALIASES = (("_add", "add_keys"), ("_search_raw", "raw_search"), ("_reset", "clear_keys"))

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Whichever name of a hook pair (``_add`` / ``add_keys``, ...) a class defines, the other becomes its alias."""
        super().__init_subclass__(**kwargs)
        for old, new in cls._HOOK_ALIASES:
            if old in cls.__dict__ and new not in cls.__dict__:
                setattr(cls, new, cls.__dict__[old])
            elif new in cls.__dict__ and old not in cls.__dict__:
                setattr(cls, old, cls.__dict__[new])

    def __init__(self, *, tie_break: str = "random", seed: int = 0) -> None:
        self.tie_break = check_tie_break(tie_break)
        self.seed = int(seed)
        # On CPU whatever the keys' device: the same seed then draws the same tie keys everywhere.
        self._generator = torch.Generator().manual_seed(self.seed)
        self._seed_buffer = torch.empty(2, dtype=torch.int64)  # the small call's seed draw, without an allocation
        self._dim: int | None = None
        self._ntotal = 0

    def __len__(self) -> int:
        """``ntotal``."""
        return self._ntotal

    @property
    def ntotal(self) -> int:
        """N, the number of keys stored."""
        return self._ntotal

    @property
    def dim(self) -> int | None:
        """D, the key dimension fixed by the first :meth:`add`; None before it."""
        return self._dim

    @property
    def capabilities(self) -> MatcherCapabilities:
        """What this matcher's searches are; the default: approximate, custom, never delegated, immutable."""
        return MatcherCapabilities()

    @property
    def generator(self) -> torch.Generator:
        """The matcher's own generator (seeded with ``seed``) used when ``search`` gets none."""
        return self._generator

    def add(self, keys: ArrayLike) -> None:
        """Append keys (N, D), converted to float32 (N may be 0; the first call fixes D); ``ValueError``
        when they are not 2-D, D differs from the fixed one, or a value is not finite."""
        keys = as_matrix(keys, "keys", "N", self._dim)
        if self._dim is None:
            self._dim = int(keys.shape[1])
        if keys.shape[0]:
            self.add_keys(keys)
            self._ntotal += int(keys.shape[0])

    def remove(self, ids: ArrayLike) -> None:
        """Delete the keys of ``ids`` and compact, as ``numpy.delete``; ``ValueError`` unless the ids are
        distinct integers in [0, ntotal), ``NotImplementedError`` where the matcher cannot (IVF)."""
        self._require_mutable("remove")
        ids = check_ids(ids, self._ntotal)
        if ids.numel():
            self.remove_keys(ids.sort().values)
            self._ntotal -= int(ids.numel())

    def replace(self, ids: ArrayLike, keys: ArrayLike) -> None:
        """Overwrite in place: key ``ids[i]`` becomes ``keys[i]``; ``ValueError`` unless the ids are distinct
        integers in [0, ntotal) and keys (n, D) finite, ``NotImplementedError`` where the matcher cannot (IVF)."""
        self._require_mutable("replace")
        ids = check_ids(ids, self._ntotal)
        keys = as_matrix(keys, "keys", "n", self._dim) if self._dim is not None or ids.numel() else None
        if keys is not None and keys.shape[0] != ids.numel():
            raise ValueError(
                f"keys must have one row per id, shape ({ids.numel()}, {self._dim}), got shape {tuple(keys.shape)}"
            )
        if ids.numel():
            self.replace_keys(ids, keys)

    def _require_mutable(self, operation: str) -> None:
        hook = f"{operation}_keys"
        if getattr(type(self), hook) is getattr(Matcher, hook):
            raise NotImplementedError(f"{type(self).__name__} cannot {operation} keys: {self.IMMUTABLE_REASON}")

    def search(
        self,
        queries: ArrayLike,
        k: int,
        generator: torch.Generator | None = None,
        *,
        seeds: TieSeeds | None = None,
        rows: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The k nearest keys of each query.

        Args:
            queries: (B, D) tensor or array, converted to float32.
            k: number of neighbours, >= 1; k > ntotal pads.
            generator: source of random tie keys for this call; default the matcher's own.
            seeds, rows: compute some rows of another search call: that call's tie seeds
                (:func:`~lazyq_torch.matchers.ties.draw_tie_seeds`; nothing is drawn) and (B,) int64
                the queries' row numbers in it; the results equal that call's rows.

        Returns:
            distances (B, k) float32 ascending, ``+inf`` for padding, and indices (B, k) int64 ids,
            ``-1`` for padding; both on the device of ``queries`` (CPU for numpy).

        Raises:
            ValueError: k < 1, k > ntotal with (B, k) results too large for the memory, queries not
                (B, D), on a device this torch cannot use, or not finite.
        """
        k = check_k(k)
        # finite values: checked here, or by the compiled small call itself before it draws (below)
        queries = as_matrix(queries, "queries", "B", self._dim, finite=False)
        n_queries = queries.shape[0]
        compiled = queries.device.type == "cpu" and kernels.available()
        small = k <= kernel_ties.SMALL_SEARCH_WIDTH and n_queries * self._ntotal * (self._dim or 0) < SMALL_SEARCH_WORK
        packed = self._kernel_keys() if compiled and small else None
        if packed is None and not all_finite(queries):
            raise ValueError(not_finite("queries", queries))
        if rows is not None and (not isinstance(rows, Tensor) or rows.shape != (n_queries,)):
            raise ValueError(
                f"rows must be a ({n_queries},) tensor of the queries' row numbers, got "
                f"{tuple(rows.shape) if isinstance(rows, Tensor) else type(rows).__name__}"
            )
        if k > self._ntotal:  # only padding beyond ntotal: refuse a k whose (B, k) results cannot fit
            try:
                check_fits(12.0 * n_queries * k, f"search(k={k}) of B={n_queries} queries among {self._ntotal} keys")
            except ValueError as err:
                raise ValueError(f"k={k} is too large: {err} (k > ntotal only pads with +inf / -1)") from None
        if self._ntotal == 0 or n_queries == 0:
            return (
                torch.full((n_queries, k), float("inf"), device=queries.device),
                torch.full((n_queries, k), -1, dtype=torch.int64, device=queries.device),
            )
        generator = self._generator if generator is None else generator
        if packed is not None:  # one compiled call, which checks finiteness before it draws the seeds
            deferred = seeds
            if seeds is None and self.tie_break == "random":
                deferred = lambda: draw_tie_seeds(generator, self._seed_buffer)  # noqa: E731
            found = kernel_ties.search_ties(
                queries.contiguous(), packed[0], self._ntotal, k, packed[1], self.tie_break, deferred, rows
            )
            if found is None:
                raise ValueError(not_finite("queries", queries))
            return found
        if seeds is None and self.tie_break == "random":
            seeds = draw_tie_seeds(generator)  # the call's one draw, whichever path searches
        found = self._search_dense(queries, k, seeds, rows) if compiled and self._dense() else None
        if found is not None:
            return found
        with torch.no_grad():
            distances, indices = search_with_ties(
                self.raw_search,
                queries,
                k,
                self._ntotal,
                tie_break=self.tie_break,
                generator=generator,
                max_bytes=self.max_block_bytes,
                seeds=seeds,
                row_ids=rows,
            )
        return distances.to(queries.device), indices.to(queries.device)

    def reset(self) -> None:
        """Remove every key (``ntotal`` becomes 0 and ``dim`` None). The generator keeps its state."""
        self.clear_keys()
        self._dim = None
        self._ntotal = 0

    def state_config(self) -> dict[str, Any]:
        """The settings that change results, as JSON-able constructor arguments: saved, and required equal on load."""
        return {"tie_break": self.tie_break, "seed": self.seed}

    def state_dict(self) -> dict[str, Any]:
        """The matcher's state, CPU tensors and JSON-able values only (safe for ``torch.load(weights_only=True)``);
        ``NotImplementedError`` where the backend does not implement :meth:`stored_keys`.

        Returns:
            ``format`` (:data:`STATE_FORMAT`), ``version``, ``class`` (the class name), ``config``
            (:meth:`state_config`), ``ntotal``, ``dim``, ``keys`` ((ntotal, D) float32, (0, 0)
            before the first add), ``generator`` (uint8) and ``extra`` (:meth:`extra_state`).
        """
        return state_of(self)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Take the keys and generator state of ``state``, a :meth:`state_dict` of the same class and
        config; else ``ValueError`` naming the reason (format, version, class, config, or entries missing,
        unexpected, inconsistent or not finite), the matcher unchanged."""
        load_state(self, state)

    def stored_keys(self) -> Tensor:
        """Hook: the keys (ntotal, D) float32 in id order (any device); called only when ntotal >= 1."""
        raise NotImplementedError(f"{type(self).__name__} cannot save its state: it does not implement stored_keys()")

    def extra_state(self) -> dict[str, Tensor]:
        """Hook: tensors besides the keys that :meth:`state_dict` saves (``extra``); default none."""
        return {}

    def check_extra_state(self, extra: dict[str, Tensor], keys: Tensor) -> None:
        """Hook: ``ValueError`` (its message starting with ``state``) unless :meth:`load_keys` can load
        ``extra`` with ``keys``; called before anything changes. Default: no entries."""
        if extra:
            raise state_error(f"extra must be empty for a {type(self).__name__}, got entries {sorted(extra)}")

    def load_keys(self, keys: Tensor, extra: dict[str, Tensor]) -> None:
        """Hook: store the checked keys (N, D) float32 CPU (N may be 0) and ``extra`` into the cleared
        matcher (``dim`` set; the base sets ``ntotal`` after). Default: :meth:`add_keys`."""
        if keys.shape[0]:
            self.add_keys(keys)

    def __repr__(self) -> str:
        fields = f"{self._describe()}ntotal={self._ntotal}, dim={self._dim}, tie_break={self.tie_break!r}"
        return f"{type(self).__name__}({fields})"

    def _describe(self) -> str:
        """Backend-specific ``key=value, `` fields of the repr."""
        return ""

    @abc.abstractmethod
    def add_keys(self, keys: Tensor) -> None:
        """Hook: store keys (N, D) float32, N >= 1, finite, D checked, on the caller's device (CPU for
        numpy); the base then adds N to ``ntotal``. Alias ``_add``."""

    @abc.abstractmethod
    def raw_search(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """Hook: top k (within the backend's candidates) of ``queries`` (B, D) float32 finite, B >= 1,
        1 <= k <= ntotal (also wider re-searches of tied rows). Alias ``_search_raw``.

        Returns (distances (B, k) float32 ascending, indices (B, k) int64), ties in any order,
        padded with ``+inf`` / ``-1``, on any device. Bit-equal keys must give bit-equal distances,
        and each row must depend on its query alone (not on the batch), as the tie rule needs.
        """

    @abc.abstractmethod
    def clear_keys(self) -> None:
        """Hook: drop every key (the base resets ``ntotal`` and ``dim``). Alias ``_reset``."""

    def remove_keys(self, ids: Tensor) -> None:
        """Hook: delete the keys of ``ids`` ((n,) int64 CPU, n >= 1, distinct, ascending, in [0, ntotal))
        and compact; the base then subtracts n from ``ntotal``. Not implemented by default."""
        raise NotImplementedError(f"{type(self).__name__} cannot remove keys: {self.IMMUTABLE_REASON}")

    def replace_keys(self, ids: Tensor, keys: Tensor) -> None:
        """Hook: key ``ids[i]`` becomes ``keys[i]`` (ids (n,) int64 CPU, n >= 1, distinct, in the caller's
        order; keys (n, D) float32 finite). Not implemented by default."""
        raise NotImplementedError(f"{type(self).__name__} cannot replace keys: {self.IMMUTABLE_REASON}")

    def _kernel_keys(self) -> tuple[Tensor, Tensor | None] | None:
        """The packed keys and block columns (:func:`~lazyq_torch.matchers.kernels.pack`) when the raw
        search is the compiled L1 scan of them (a small search is then one compiled call); else None."""
        return None

    DENSE_BLOCK = 2**20
    """Distances per block of rows on the dense search path (4 MiB of float32)."""

    def _dense(self) -> bool:
        """Whether a CPU search takes the dense path; by default when the backend overrides :meth:`_distances`."""
        return type(self)._distances is not Matcher._distances

    def _dense_rows(self) -> int:
        """Query rows per block of the dense path."""
        return max(1, self.DENSE_BLOCK // self._ntotal)

    def _distances(self, queries: Tensor) -> Tensor:
        """(B, N) float32 CPU contiguous distances of every key to each query, bit for bit the raw
        search's; the dense path selects each row's k from them in one compiled pass."""
        raise NotImplementedError

    def _search_dense(
        self, queries: Tensor, k: int, seeds: TieSeeds | None, rows: Tensor | None
    ) -> tuple[Tensor, Tensor] | None:
        """:meth:`search` by :meth:`_distances` blocks and the compiled tie selection; None when a
        distance overflowed to +inf (the general path then searches, with the same seeds)."""
        rows = torch.arange(queries.shape[0]) if rows is None else rows.cpu()
        block = self._dense_rows()
        found = []
        with torch.no_grad():
            for start in range(0, queries.shape[0], block):
                distances = self._distances(queries[start : start + block])
                if not all_finite(distances):
                    return None
                found.append(kernel_ties.select_ties(distances, k, self.tie_break, seeds, rows[start : start + block]))
        return found[0] if len(found) == 1 else tuple(torch.cat(part) for part in zip(*found))
