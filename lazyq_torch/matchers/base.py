"""The :class:`Matcher` interface: exact or approximate k-nearest-neighbour search (docs/design.md §7).

A backend implements a few small hooks (:meth:`Matcher.add_keys`, :meth:`Matcher.raw_search`,
:meth:`Matcher.clear_keys`; optionally :meth:`Matcher.remove_keys`, :meth:`Matcher.replace_keys`,
:meth:`Matcher.stored_keys`); the base class validates inputs, keeps ``ntotal`` and ``dim``,
handles empty databases and padding, moves results to the queries' device, breaks ties
(:mod:`lazyq_torch.matchers.ties`) and saves and loads states, so every backend has the same
contract. The class docstring of :class:`Matcher` states what each hook may assume.
"""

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

__all__ = [  # the input checks and the state helpers are also importable from here (their former home)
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
    """The tensors of ``chunks`` (added one batch at a time, e.g. one exploration step each) as
    one, concatenated in place on first use; None when there are none."""
    if not chunks:
        return None
    if len(chunks) > 1:
        chunks[:] = [torch.cat(chunks)]
    return chunks[0]


SMALL_SEARCH_WORK = 1 << 22
"""Below this many query-key-component terms (B N D) a search of the compiled L1 scan is one
compiled call (:meth:`Matcher._kernel_keys`)."""


INVERTED_LISTS_REASON = (
    "its inverted lists are trained on the keys as added (rebuild it with reset() and add(), "
    "or use an exact matcher: cdist, kernel, faiss_flat or auto)"
)
"""Why the IVF matchers refuse :meth:`Matcher.remove` and :meth:`Matcher.replace` (their ``IMMUTABLE_REASON``)."""


@dataclasses.dataclass(frozen=True)
class MatcherCapabilities:
    """What a matcher's searches are, for consumers that choose their path from it (the lazy
    policy: :mod:`lazyq_torch.lazy.backends`).

    Attributes:
        exact: the true k nearest keys (up to float rounding of the distance sums), ties broken
            by the matcher's rule; False for approximate indexes (IVF).
        metric: ``"l1"`` (the default of every library backend) or ``"l2"`` (``metric="l2"`` of
            the cdist, FAISS flat and auto matchers); ``"l<p>"`` for :class:`CdistMatcher` with
            another p.
        engine: what computes the distances: ``"kernel"`` (the compiled exact L1 of
            :mod:`lazyq_torch.matchers.kernels`), ``"torch"``, ``"faiss"``, or ``"custom"``.
        device: where the searches run (``"cpu"``, ``"cuda"``, ...); None: the keys' device.
        delegate: a consumer may compute this matcher's searches with another exact engine of
            the same metric and the same tie rule (results differ at most by the rounding of the
            distance sums): True for the exact torch and kernel matchers and ``auto``; False for
            FAISS, whose point in an ablation is that FAISS does the searches, and by default for
            a user's own matcher.
        mutable: :meth:`Matcher.remove` and :meth:`Matcher.replace` work (the exact matchers);
            False where they raise ``NotImplementedError`` (the IVF matchers, whose lists are
            trained on the keys as added).
    """

    exact: bool = False
    metric: str = "l1"
    engine: str = "custom"
    device: str | None = None
    delegate: bool = False
    mutable: bool = False


class Matcher(abc.ABC):
    """k-nearest-neighbour search over a database of keys (L1 by default, L2 where a matcher takes
    ``metric="l2"``).

    Distances are true distances (never squared), so every backend agrees with a brute-force
    reference up to ties. ``search`` pads with ``+inf`` / ``-1`` when fewer than k results exist.
    Ties are broken per query, uniformly at random (``tie_break="random"``, docs/design.md §4)
    from the matcher's own generator seeded with ``seed``, or to the lower index
    (``tie_break="index"``).

    **Ids.** A key's id is its row in the stored keys: ``add`` appends (ids ``ntotal`` and up),
    :meth:`replace` overwrites keys in place (every id stays), :meth:`remove` deletes keys and
    compacts, as ``numpy.delete`` (the keys after a removed one move down, in their order: ids
    stay dense, ``0 .. ntotal - 1``). A capacity-bounded memory (MFEC, NEC) keeps its slots by
    ``replace``; ``len(matcher)`` is ``ntotal``.

    **State.** :meth:`state_dict` is a dict of tensors and JSON-able values (no Python objects),
    so ``torch.save(matcher.state_dict(), path)`` then ``torch.load(path, weights_only=True)``
    never unpickles code; :meth:`load_state_dict` refuses a state of another format, version,
    class or configuration, or with inconsistent or non-finite tensors, naming the reason, and
    leaves the matcher unchanged then.

    **Writing a backend.** A subclass implements three hooks and may implement four more; the
    base class calls them only with validated inputs:

    * :meth:`add_keys` ``(keys)``: store keys (N, D) float32, N >= 1, finite, D already checked
      (the first add fixes D), on the device the caller gave them (CPU for numpy). The base then
      adds N to ``ntotal``.
    * :meth:`raw_search` ``(queries, k)``: (B, D) float32 finite queries, B >= 1, 1 <= k <=
      ``ntotal`` (also wider re-searches of tied rows, up to ``ntotal``); returns (distances
      (B, k) float32 ascending, indices (B, k) int64), ties in any order, padded with ``+inf``
      / ``-1``, on any device. Bit-equal keys must give bit-equal distances to a query, and each
      row must depend on its query row alone (not on the batch), as the tie rule needs.
    * :meth:`clear_keys` ``()``: drop every key (the base resets ``ntotal`` and ``dim``).
    * optional :meth:`remove_keys` ``(ids)``: ids (n,) int64 CPU, n >= 1, distinct, ascending,
      in [0, ntotal): delete those keys and compact (the base subtracts n from ``ntotal``).
    * optional :meth:`replace_keys` ``(ids, keys)``: ids (n,) int64 CPU, n >= 1, distinct, in
      the caller's order; keys (n, D) float32 finite: key ``ids[i]`` becomes ``keys[i]``.
    * optional :meth:`stored_keys` ``()``: the keys (ntotal, D) float32 in id order (what
      :meth:`state_dict` saves), and :meth:`load_keys` / :meth:`extra_state` where a backend
      keeps more than its keys (the IVF matchers' centroids).

    The capabilities (:attr:`capabilities`, a :class:`MatcherCapabilities`) say what the
    searches are; the default is the most cautious (approximate, never delegated, immutable).
    :meth:`state_config` lists the settings that change results (saved and checked on load).
    The hooks' former names ``_add``, ``_search_raw`` and ``_reset`` keep working: a subclass
    defining either name of a pair gets the other as an alias.

    Args:
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the matcher's CPU ``torch.Generator`` used for random tie-breaking.

    Attributes:
        tie_break: the tie-breaking rule.
        seed: the seed of the generator.
        max_block_bytes: memory budget of one block of candidates while resolving ties.
    """

    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES

    IMMUTABLE_REASON = "it does not implement remove_keys / replace_keys"
    """Why :meth:`remove` and :meth:`replace` are refused when the backend does not implement them."""

    _HOOK_ALIASES = (("_add", "add_keys"), ("_search_raw", "raw_search"), ("_reset", "clear_keys"))

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Whichever name of a hook pair (``_add`` / ``add_keys``, ...) a class defines, the other
        becomes its alias in that class, so callers of either name reach the most derived one."""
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
        """``ntotal``: the number of keys stored."""
        return self._ntotal

    @property
    def ntotal(self) -> int:
        """N, the number of keys added since construction or the last :meth:`reset`."""
        return self._ntotal

    @property
    def dim(self) -> int | None:
        """D, the key dimension fixed by the first :meth:`add`; None before it."""
        return self._dim

    @property
    def capabilities(self) -> MatcherCapabilities:
        """What this matcher's searches are (:class:`MatcherCapabilities`). The default is the
        most cautious: approximate, computed by the matcher itself, never delegated; a backend
        overrides it."""
        return MatcherCapabilities()

    @property
    def generator(self) -> torch.Generator:
        """The matcher's own generator (seeded with ``seed``) used when ``search`` gets none."""
        return self._generator

    def add(self, keys: ArrayLike) -> None:
        """Append keys; the first call fixes D.

        Args:
            keys: (N, D) tensor or array, converted to float32; N may be 0.

        Raises:
            ValueError: keys are not 2-D, D differs from the fixed one, or a value is not finite.
        """
        keys = as_matrix(keys, "keys", "N", self._dim)
        if self._dim is None:
            self._dim = int(keys.shape[1])
        if keys.shape[0]:
            self.add_keys(keys)
            self._ntotal += int(keys.shape[0])

    def remove(self, ids: ArrayLike) -> None:
        """Delete the keys of ``ids`` and compact: the keys after a removed one move down, in
        their order (``numpy.delete``'s ids); ``ntotal`` drops by ``len(ids)``, ``dim`` stays.

        Args:
            ids: distinct integer ids in [0, ntotal) (an int, a sequence, an array or a tensor).

        Raises:
            NotImplementedError: this matcher cannot remove keys (the IVF matchers).
            ValueError: an id out of range, repeated or not an integer.
        """
        self._require_mutable("remove")
        ids = check_ids(ids, self._ntotal)
        if ids.numel():
            self.remove_keys(ids.sort().values)
            self._ntotal -= int(ids.numel())

    def replace(self, ids: ArrayLike, keys: ArrayLike) -> None:
        """Overwrite the keys of ``ids`` with ``keys`` in place: every id stays (a capacity-bounded
        memory writes its oldest slots this way instead of rebuilding the index).

        Args:
            ids: (n,) distinct integer ids in [0, ntotal).
            keys: (n, D) the new keys, converted to float32; row i replaces key ``ids[i]``.

        Raises:
            NotImplementedError: this matcher cannot replace keys (the IVF matchers).
            ValueError: an id out of range, repeated or not an integer; keys not (n, D) or not finite.
        """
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
        """``NotImplementedError`` naming the class, before any id is looked at, unless the backend
        implements the hook of ``operation`` (``"remove"`` or ``"replace"``)."""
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
        """The k nearest keys of each query by the matcher's distance (L1 unless ``metric="l2"``).

        Args:
            queries: (B, D) tensor or array, converted to float32.
            k: number of neighbours, >= 1; k > ntotal pads.
            generator: source of random tie keys for this call; default the matcher's own.
            seeds, rows: compute some rows of another search call instead: that call's tie
                seeds (:func:`~lazyq_torch.matchers.ties.draw_tie_seeds`; nothing is drawn from
                the generator) and (B,) int64 the queries' row numbers in it. The rows' results
                equal that call's rows (ties depend only on distances, row numbers and seeds),
                so a consumer can search only the rows it needs (``LazyQPolicy.act`` does).

        Returns:
            distances: (B, k) float32, ascending per row, ``+inf`` for padding.
            indices: (B, k) int64 ids (rows of the stored keys: the order of addition, changed
                only by :meth:`remove`), ``-1`` for padding.
            Both on the device of ``queries`` (CPU for numpy).

        Raises:
            ValueError: k < 1, k > ntotal with (B, k) results too large for the available memory,
                queries are not 2-D or on a device this torch cannot use (CUDA without CUDA),
                D differs from the keys', or a value is not finite.
        """
        k = check_k(k)
        # finite values: checked here, or by the compiled small call itself before it draws (below)
        queries = as_matrix(queries, "queries", "B", self._dim, finite=False)
        n_queries = queries.shape[0]
        packed = None
        if queries.device.type == "cpu" and k <= kernel_ties.SMALL_SEARCH_WIDTH and kernels.available():
            packed = self._kernel_keys()
            if packed is not None and n_queries * self._ntotal * self._dim >= SMALL_SEARCH_WORK:
                packed = None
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
        if packed is not None and n_queries and self._ntotal:  # one compiled call, which checks finiteness
            deferred = seeds
            if seeds is None and self.tie_break == "random":  # drawn once the queries are known finite
                deferred = lambda: draw_tie_seeds(generator, self._seed_buffer)  # noqa: E731
            found = kernel_ties.search_ties(
                queries.contiguous(), packed[0], self._ntotal, k, packed[1], self.tie_break, deferred, rows
            )
            if found is None:
                raise ValueError(not_finite("queries", queries))
            return found
        if seeds is None and self.tie_break == "random":
            seeds = draw_tie_seeds(generator)  # the call's one draw, whichever path searches
        if queries.device.type == "cpu" and kernels.available():  # the compiled tie selection
            found = self._search_dense(queries, k, seeds, rows) if self._dense() else None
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

    # ----------------------------------------------------------------- state

    def state_config(self) -> dict[str, Any]:
        """The settings that change this matcher's results, as constructor arguments (JSON-able):
        saved by :meth:`state_dict` and required equal by :meth:`load_state_dict`. A backend
        with more such settings extends it."""
        return {"tie_break": self.tie_break, "seed": self.seed}

    def state_dict(self) -> dict[str, Any]:
        """The matcher's state: its keys, its generator and its configuration.

        Returns:
            a dict of tensors (CPU) and JSON-able values: ``format`` (:data:`STATE_FORMAT`),
            ``version``, ``class`` (the class name), ``config`` (:meth:`state_config`),
            ``ntotal``, ``dim``, ``keys`` ((ntotal, D) float32, (0, 0) before the first add),
            ``generator`` (the tie generator's state, uint8) and ``extra`` (a backend's tensors,
            :meth:`extra_state`). Safe to save with ``torch.save`` and to read back with
            ``torch.load(path, weights_only=True)``.

        Raises:
            NotImplementedError: the backend does not implement :meth:`stored_keys`.
        """
        return state_of(self)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Replace this matcher's keys and generator state by those of ``state`` (a
        :meth:`state_dict` of a matcher of the same class and :meth:`state_config`): its searches
        then give what the saved matcher's would have given.

        Raises:
            ValueError: ``state`` is not a matcher state, of another version, class or
                configuration, or its entries are missing, unexpected, inconsistent or not finite
                (the message says which); the matcher is then unchanged.
        """
        load_state(self, state)

    def stored_keys(self) -> Tensor:
        """Hook: the stored keys (ntotal, D) float32 in id order (any device), for :meth:`state_dict`;
        called only when ntotal >= 1. The default refuses."""
        raise NotImplementedError(f"{type(self).__name__} cannot save its state: it does not implement stored_keys()")

    def extra_state(self) -> dict[str, Tensor]:
        """Hook: tensors besides the keys that :meth:`state_dict` saves (``extra``); default none."""
        return {}

    def check_extra_state(self, extra: dict[str, Tensor], keys: Tensor) -> None:
        """Hook: ``ValueError`` (message starting with ``state``) unless ``extra`` is what
        :meth:`load_keys` can load with ``keys``; called before anything changes. Default: no
        entries."""
        if extra:
            raise state_error(f"extra must be empty for a {type(self).__name__}, got entries {sorted(extra)}")

    def load_keys(self, keys: Tensor, extra: dict[str, Tensor]) -> None:
        """Hook: store the checked keys (N, D) float32 CPU (N may be 0) and ``extra`` of a state
        into the cleared matcher (``dim`` already set; the base sets ``ntotal`` after). The
        default adds them (:meth:`add_keys`)."""
        if keys.shape[0]:
            self.add_keys(keys)

    def __repr__(self) -> str:
        fields = f"{self._describe()}ntotal={self._ntotal}, dim={self._dim}, tie_break={self.tie_break!r}"
        return f"{type(self).__name__}({fields})"

    def _describe(self) -> str:
        """Backend-specific ``key=value, `` fields for :meth:`__repr__`."""
        return ""

    @abc.abstractmethod
    def add_keys(self, keys: Tensor) -> None:
        """Hook: store keys (N, D) float32, N >= 1, finite, D already checked (alias ``_add``)."""

    @abc.abstractmethod
    def raw_search(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """Hook: exact top-k (within the backend's candidates) of ``queries`` (B, D) float32,
        1 <= k <= ntotal (alias ``_search_raw``).

        Returns (distances (B, k) float32 ascending, indices (B, k) int64), ties in any order,
        padded with ``+inf`` / ``-1``, on any device. Distances must be computed so that
        bit-equal keys give bit-equal distances to a query.
        """

    @abc.abstractmethod
    def clear_keys(self) -> None:
        """Hook: drop every stored key (alias ``_reset``)."""

    def remove_keys(self, ids: Tensor) -> None:
        """Hook: delete the keys of ``ids`` ((n,) int64 CPU, distinct, ascending, in [0, ntotal))
        and compact; not implemented by default (:meth:`remove` then refuses)."""
        raise NotImplementedError(f"{type(self).__name__} cannot remove keys: {self.IMMUTABLE_REASON}")

    def replace_keys(self, ids: Tensor, keys: Tensor) -> None:
        """Hook: key ``ids[i]`` becomes ``keys[i]`` (ids (n,) int64 CPU distinct, keys (n, D)
        float32 finite); not implemented by default (:meth:`replace` then refuses)."""
        raise NotImplementedError(f"{type(self).__name__} cannot replace keys: {self.IMMUTABLE_REASON}")

    def _kernel_keys(self) -> tuple[Tensor, Tensor | None] | None:
        """The packed keys and block columns (:func:`~lazyq_torch.matchers.kernels.pack`,
        :func:`~lazyq_torch.matchers.kernels.sparse_columns`) when this backend's raw search is
        the compiled L1 scan of them: :meth:`search` then makes a small call in one compiled
        call (:func:`~lazyq_torch.matchers.kernel_ties.search_ties`, the same results). None (the
        default) for every other engine."""
        return None

    DENSE_BLOCK = 2**20
    """Distances per block of rows on the dense search path (4 MiB of float32)."""

    def _dense(self) -> bool:
        """Whether :meth:`search` on CPU takes the dense path (:meth:`_distances` and the compiled
        tie selection); by default when the backend overrides :meth:`_distances`."""
        return type(self)._distances is not Matcher._distances

    def _dense_rows(self) -> int:
        """Query rows per block of the dense path (:data:`DENSE_BLOCK` distances, at least one row)."""
        return max(1, self.DENSE_BLOCK // self._ntotal)

    def _distances(self, queries: Tensor) -> Tensor:
        """(B, N) float32 CPU contiguous: every key's distance to each query (B, D) float32 CPU,
        bit for bit as the backend's raw search computes them. A backend that can compute them
        cheaply overrides this; :meth:`search` then selects each row's k with the tie rule in one
        compiled pass (:func:`~lazyq_torch.matchers.kernel_ties.select_ties`) instead of a search of
        width k + 1 and re-searches of the rows tied at the k-th distance (the same results)."""
        raise NotImplementedError

    def _search_dense(
        self, queries: Tensor, k: int, seeds: TieSeeds | None, rows: Tensor | None
    ) -> tuple[Tensor, Tensor] | None:
        """:meth:`search` by :meth:`_distances` blocks and the compiled tie selection; None when
        a distance overflowed to +inf (the general path then searches, with the same seeds)."""
        n_queries = queries.shape[0]
        rows = torch.arange(n_queries) if rows is None else rows.cpu()
        block = self._dense_rows()
        out_d, out_i = [], []
        with torch.no_grad():
            for start in range(0, n_queries, block):
                stop = min(n_queries, start + block)
                distances = self._distances(queries[start:stop])
                if not all_finite(distances):
                    return None
                d, i = kernel_ties.select_ties(distances, k, self.tie_break, seeds, rows[start:stop])
                out_d.append(d)
                out_i.append(i)
        if len(out_d) == 1:
            return out_d[0], out_i[0]
        return torch.cat(out_d), torch.cat(out_i)
