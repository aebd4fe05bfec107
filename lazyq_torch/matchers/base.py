"""The :class:`Matcher` interface: exact or approximate L1 k-nearest-neighbour search (DESIGN §7).

A backend implements three small methods (``_add``, ``_search_raw``, ``_reset``); the base class
validates inputs, keeps ``ntotal`` and ``dim``, handles empty databases and padding, moves results
to the queries' device and breaks ties (:mod:`lazyq_torch.matchers.ties`), so every backend has
the same contract.
"""

from __future__ import annotations

import abc
import dataclasses
import numbers
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.checks import all_finite, check_device, check_fits
from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.ties import (DEFAULT_MAX_BLOCK_BYTES, TieSeeds, check_tie_break, draw_tie_seeds,
                                       search_with_ties)

ArrayLike = Any
"""A torch tensor, a numpy array, or anything ``torch.as_tensor`` takes."""


def as_matrix(data: ArrayLike, name: str, rows: str, dim: int | None) -> Tensor:
    """Convert ``data`` to a finite float32 tensor of shape (rows, dim), or raise ``ValueError``.

    Args:
        data: (N, D) tensor or array.
        name: what ``data`` is, for the error message (``"keys"``, ``"queries"``).
        rows: the letter of the first axis in the message (``"N"``, ``"B"``).
        dim: the required D, or None to accept any D >= 1.

    Returns:
        (N, D) float32 tensor on ``data``'s device (CPU for numpy), detached.
    """
    if isinstance(data, np.ndarray):
        with np.errstate(over="ignore"):  # overflow to inf is reported below as a ValueError
            array = np.asarray(data, dtype=np.float32)
        # torch.from_numpy warns on read-only arrays (e.g. np.broadcast_to, memory maps).
        tensor = torch.from_numpy(array if array.flags.writeable else array.copy())
    else:
        if isinstance(data, Tensor):
            check_device(data, name)
        tensor = torch.as_tensor(data).detach()
    expected = f"({rows}, {dim if dim is not None else 'D'})"
    if tensor.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array of shape {expected}, got shape {tuple(tensor.shape)}")
    if dim is not None and tensor.shape[1] != dim:
        raise ValueError(
            f"{name} must have shape {expected} (D = {dim} was fixed by the first add), got shape {tuple(tensor.shape)}"
        )
    if tensor.shape[1] < 1:
        raise ValueError(f"{name} must have shape {expected} with D >= 1, got shape {tuple(tensor.shape)}")
    tensor = tensor.to(torch.float32)
    # After the float32 conversion, so float64 values that overflow float32 are caught too.
    if not all_finite(tensor):
        raise ValueError(f"{name} of shape {tuple(tensor.shape)} contain NaN or infinite values")
    return tensor


def check_k(k: int) -> int:
    """Return ``k`` as an int or raise ``ValueError`` unless it is an integer >= 1."""
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    return int(k)


def joined(chunks: list[Tensor]) -> Tensor | None:
    """The tensors of ``chunks`` (added one batch at a time, e.g. one exploration step each) as
    one, concatenated in place on first use; None when there are none."""
    if not chunks:
        return None
    if len(chunks) > 1:
        chunks[:] = [torch.cat(chunks)]
    return chunks[0]


_ROW_NUMBERS = torch.arange(256)
"""Row numbers 0, 1, ... of a call, shared (read only) by the small searches' tie selections."""


def row_numbers(n_rows: int) -> Tensor:
    """(>= n_rows,) int64 CPU contiguous: 0, 1, ..., the rows' numbers of a call of ``n_rows``
    queries (a shared tensor, grown when needed; read it, never write it)."""
    global _ROW_NUMBERS
    if _ROW_NUMBERS.shape[0] < n_rows:
        _ROW_NUMBERS = torch.arange(max(n_rows, 2 * _ROW_NUMBERS.shape[0]))
    return _ROW_NUMBERS


@dataclasses.dataclass(frozen=True)
class MatcherCapabilities:
    """What a matcher's searches are, for consumers that choose their path from it (the lazy
    policy: :mod:`lazyq_torch.lazy.backends`).

    Attributes:
        exact: the true k nearest keys (up to float rounding of the distance sums), ties broken
            by the matcher's rule; False for approximate indexes (IVF).
        metric: ``"l1"`` for every library backend; ``"l<p>"`` for :class:`CdistMatcher` with p != 1.
        engine: what computes the distances: ``"kernel"`` (the compiled exact L1 of
            :mod:`lazyq_torch.matchers.kernels`), ``"torch"``, ``"faiss"``, or ``"custom"``.
        device: where the searches run (``"cpu"``, ``"cuda"``, ...); None: the keys' device.
        delegate: a consumer may compute this matcher's searches with another exact engine of
            the same metric and the same tie rule (results differ at most by the rounding of the
            distance sums): True for the exact torch and kernel matchers and ``auto``; False for
            FAISS, whose point in an ablation is that FAISS does the searches, and by default for
            a user's own matcher.
    """

    exact: bool = False
    metric: str = "l1"
    engine: str = "custom"
    device: str | None = None
    delegate: bool = False


class Matcher(abc.ABC):
    """L1 k-nearest-neighbour search over a growing database of keys.

    Distances are true L1 distances (never squared), so every backend agrees with a brute-force
    reference up to ties. ``search`` pads with ``+inf`` / ``-1`` when fewer than k results exist.
    Ties are broken per query, uniformly at random (``tie_break="random"``, DESIGN §4) from the
    matcher's own generator seeded with ``seed``, or to the lower index (``tie_break="index"``).

    Args:
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the matcher's CPU ``torch.Generator`` used for random tie-breaking.

    Attributes:
        tie_break: the tie-breaking rule.
        seed: the seed of the generator.
        max_block_bytes: memory budget of one block of candidates while resolving ties.
    """

    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES

    def __init__(self, *, tie_break: str = "random", seed: int = 0) -> None:
        self.tie_break = check_tie_break(tie_break)
        self.seed = int(seed)
        # On CPU whatever the keys' device: the same seed then draws the same tie keys everywhere.
        self._generator = torch.Generator().manual_seed(self.seed)
        self._dim: int | None = None
        self._ntotal = 0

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
            self._add(keys)
            self._ntotal += int(keys.shape[0])

    def search(self, queries: ArrayLike, k: int, generator: torch.Generator | None = None, *,
               seeds: TieSeeds | None = None, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The k nearest keys of each query by L1 distance.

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
            indices: (B, k) int64 indices into the keys in order of addition, ``-1`` for padding.
            Both on the device of ``queries`` (CPU for numpy).

        Raises:
            ValueError: k < 1, k > ntotal with (B, k) results too large for the available memory,
                queries are not 2-D or on a device this torch cannot use (CUDA without CUDA),
                D differs from the keys', or a value is not finite.
        """
        small = self._search_small(queries, k, generator, seeds, rows)
        if small is not None:
            return small
        k = check_k(k)
        queries = as_matrix(queries, "queries", "B", self._dim)
        n_queries = queries.shape[0]
        if rows is not None and (not isinstance(rows, Tensor) or rows.shape != (n_queries,)):
            raise ValueError(f"rows must be a ({n_queries},) tensor of the queries' row numbers, got "
                             f"{tuple(rows.shape) if isinstance(rows, Tensor) else type(rows).__name__}")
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
        if queries.device.type == "cpu" and self._dense() and kernels.available():
            return self._search_dense(queries, k, self._generator if generator is None else generator, seeds, rows)
        with torch.no_grad():
            distances, indices = search_with_ties(
                self._search_raw,
                queries,
                k,
                self._ntotal,
                tie_break=self.tie_break,
                generator=self._generator if generator is None else generator,
                max_bytes=self.max_block_bytes,
                seeds=seeds,
                row_ids=rows,
            )
        return distances.to(queries.device), indices.to(queries.device)

    def reset(self) -> None:
        """Remove every key (``ntotal`` becomes 0 and ``dim`` None). The generator keeps its state."""
        self._reset()
        self._dim = None
        self._ntotal = 0

    def __repr__(self) -> str:
        fields = f"{self._describe()}ntotal={self._ntotal}, dim={self._dim}, tie_break={self.tie_break!r}"
        return f"{type(self).__name__}({fields})"

    def _describe(self) -> str:
        """Backend-specific ``key=value, `` fields for :meth:`__repr__`."""
        return ""

    @abc.abstractmethod
    def _add(self, keys: Tensor) -> None:
        """Store keys (N, D) float32, N >= 1, D already checked."""

    @abc.abstractmethod
    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """Exact top-k (within the backend's candidates) of ``queries`` (B, D) float32, 1 <= k <= ntotal.

        Returns (distances (B, k) float32 ascending, indices (B, k) int64), ties in any order,
        padded with ``+inf`` / ``-1``, on any device. Distances must be computed so that
        bit-equal keys give bit-equal distances to a query.
        """

    @abc.abstractmethod
    def _reset(self) -> None:
        """Drop every stored key."""

    def _search_small(self, queries: Any, k: int, generator: torch.Generator | None, seeds: TieSeeds | None,
                      rows: Tensor | None) -> tuple[Tensor, Tensor] | None:
        """A backend's whole :meth:`search` of a small call in one step, or None (the general
        path). It must give the general path's results and errors; the default declines."""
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
        compiled pass (:func:`~lazyq_torch.matchers.kernels.select_ties`) instead of a search of
        width k + 1 and re-searches of the rows tied at the k-th distance (the same results)."""
        raise NotImplementedError

    def _search_dense(self, queries: Tensor, k: int, generator: torch.Generator, seeds: TieSeeds | None,
                      rows: Tensor | None) -> tuple[Tensor, Tensor]:
        """:meth:`search` by :meth:`_distances` blocks and the compiled tie selection."""
        if self.tie_break == "random" and seeds is None:
            seeds = draw_tie_seeds(generator)  # the call's one draw, as search_with_ties's
        n_queries = queries.shape[0]
        if rows is None:
            rows = torch.arange(n_queries)
        block = self._dense_rows()
        if n_queries <= block:  # one block (every per-step search)
            return kernels.select_ties(self._distances(queries), k, self.tie_break, seeds, rows.cpu())
        out_d, out_i = [], []
        with torch.no_grad():
            for start in range(0, n_queries, block):
                stop = min(n_queries, start + block)
                distances = self._distances(queries[start:stop])
                d, i = kernels.select_ties(distances, k, self.tie_break, seeds, rows[start:stop].cpu())
                out_d.append(d)
                out_i.append(i)
        if len(out_d) == 1:
            return out_d[0], out_i[0]
        return torch.cat(out_d), torch.cat(out_i)
