"""Memory coherence: the section 4 analysis of the paper (Fig. 3 and 4; docs/design.md §5).

Every memory entry is used as a query. Its *set of size k* is the entry itself plus its k - 1
nearest other entries in the key space ``[s, w * a]`` (L1; ties broken uniformly at random),
so k = 1 is the entry alone. A set gets the pessimistic class: negative if any utility is -1,
else null if any is 0, else positive (the minimum utility over the set). :func:`coherence`
reports the fraction of each class for each k, for the real memory or for an *incoherent*
one where the k - 1 others are drawn uniformly at random from the rest of the memory.

With class fractions p+, p0, p- of the whole memory and k independent draws, the incoherent
fractions are exactly (:func:`incoherent_analytic`)::

    P+(k) = p+^k,    P0(k) = (p+ + p0)^k - p+^k,    P-(k) = 1 - (1 - p-)^k.

The paper's pseudo-code (:func:`paper_pseudocode`) differs: at each step i it *squares* the
values of step i - 1 (``r+(i) = r+(i-1) * r+(i-1)`` ...), which combines two sets of the
previous size, so its value at step i describes sets of 2^(i-1) elements, not i. Both agree
for k = 1 and 2 and differ from k = 3 on; this package implements the formula above and keeps
the pseudo-code only to show the difference.

Example:
    >>> table = incoherent_analytic(**PAPER_FRACTIONS_ARGS, set_sizes=[1, 2])
    >>> [round(v, 3) for v in table["negative"]]
    [0.212, 0.379]
"""

from __future__ import annotations

import math
import warnings
from typing import Iterable, Union

import torch

__all__ = [
    "coherence",
    "incoherent_analytic",
    "paper_pseudocode",
    "PAPER_FRACTIONS",
    "PAPER_FRACTIONS_ARGS",
    "CLASSES",
]

#: Class fractions of the paper's 10,000-entry memory (section 4).
PAPER_FRACTIONS = {"positive": 0.210, "null": 0.578, "negative": 0.212}
#: The same, as keyword arguments of :func:`incoherent_analytic` and :func:`paper_pseudocode`.
PAPER_FRACTIONS_ARGS = {"p_pos": 0.210, "p_null": 0.578, "p_neg": 0.212}
#: Names of the classes, in the order of the returned tables.
CLASSES = ("positive", "null", "negative")

# Target number of float32 elements of one (chunk, N) distance block: 2**24 = 64 MB.
_BLOCK_ELEMENTS = 2**24


def _check_set_sizes(set_sizes: Iterable[int], limit: Union[int, None] = None) -> list[int]:
    sizes = list(set_sizes)
    if not sizes:
        raise ValueError("set_sizes must not be empty")
    for k in sizes:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"set_sizes must be positive ints, got {k!r}")
    if limit is not None and max(sizes) > limit:
        raise ValueError(f"set size {max(sizes)} exceeds the memory size N = {limit}")
    return sizes


def _check_fractions(p_pos: float, p_null: float, p_neg: float) -> tuple[float, float, float]:
    values = (float(p_pos), float(p_null), float(p_neg))
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in values):
        raise ValueError(f"class fractions must lie in [0, 1], got {values}")
    if abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"class fractions must sum to 1, got {values} (sum {sum(values)})")
    return values


def _table(sizes: list[int], rows: list[tuple[float, float, float]]) -> dict:
    return {
        "k": list(sizes),
        "positive": [row[0] for row in rows],
        "null": [row[1] for row in rows],
        "negative": [row[2] for row in rows],
    }


def coherence(
    memory,
    set_sizes: Iterable[int] = range(1, 11),
    incoherent: bool = False,
    matcher="cdist",
    seed: int = 0,
    action_weight: float = 1.0,
    progress: bool = False,
    chunk_size: Union[int, None] = None,
) -> dict:
    """Class fractions of the similar sets of every memory entry (paper section 4, Fig. 3).

    Real version: one k-nearest-neighbour search of every key of ``memory.keys(action_weight)``
    (N, D + 2) against the memory with kmax = max(set_sizes) results, ties broken at random;
    the entry itself is removed from its results (when more exact duplicates than kmax tie at
    distance 0 and the entry is not among the results, the last result is dropped instead),
    leaving its kmax - 1 nearest others in order; the set of size k is the entry plus the first
    k - 1 of them, so one search serves every k. Queries are processed in chunks so that memory
    stays bounded (N = 200,000 works).

    Incoherent version: the k - 1 others of each entry are drawn uniformly at random *with
    replacement* from the N - 1 other entries (independent draws, as the analytic formula of
    :func:`incoherent_analytic` assumes), from a generator seeded with ``seed``; the sets of
    one entry are nested prefixes of one draw of kmax - 1 others.

    k = 1 gives the memory's own class fractions exactly (``memory.utility_fractions()``).

    Args:
        memory: a :class:`~lazyq_torch.memory.LazyMemory` of N entries.
        set_sizes: the set sizes k (each in [1, N]); the table follows their order.
        incoherent: draw the sets at random instead of by similarity.
        matcher: a matcher name for ``lazyq_torch.matchers.make_matcher`` (built with
            ``tie_break="random", seed=seed``), or a matcher instance (e.g. ``faiss_ivf`` for an
            approximate large-memory analysis), which is ``reset()`` and filled with the keys;
            an instance should break ties at random. Unused when ``incoherent``.
        seed: seed of the tie-breaking (real) or of the random sets (incoherent).
        action_weight: w of the key space ``[s, w * a]``.
        progress: show a tqdm progress bar over the query chunks.
        chunk_size: queries per search; None picks about 2**24 / N (64 MB distance blocks).

    Returns:
        ``{"k": [k...], "positive": [...], "null": [...], "negative": [...]}``, equal-length lists,
        fractions in [0, 1] that sum to 1 for each k.

    Example:
        >>> table = coherence(memory, set_sizes=range(1, 11))  # doctest: +SKIP
        >>> table["negative"][0] == memory.utility_fractions()["negative"]  # doctest: +SKIP
        True
    """
    n = len(memory)
    if n == 0:
        raise ValueError("coherence of an empty memory")
    sizes = _check_set_sizes(set_sizes, limit=n)
    kmax = max(sizes)
    device = memory.device
    utilities = memory.utilities
    if chunk_size is None:
        chunk_size = max(16, min(8192, _BLOCK_ELEMENTS // n))
    elif isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")

    keys = None
    generator = None
    if incoherent:
        generator = torch.Generator(device=device)
        generator.manual_seed(int(seed))
    elif kmax > 1:
        keys = memory.keys(action_weight)
        if isinstance(matcher, str):
            from lazyq_torch.matchers import make_matcher

            matcher = make_matcher(matcher, tie_break="random", seed=int(seed))
        else:
            matcher.reset()
        matcher.add(keys)

    # class_counts[c, j]: number of sets of size j + 1 in class CLASSES[c].
    class_counts = torch.zeros(3, kmax, dtype=torch.int64, device=device)
    short_sets = 0
    starts = range(0, n, chunk_size)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="coherence", unit="chunk", leave=False)
    for start in starts:
        query_index = torch.arange(start, min(start + chunk_size, n), device=device)
        batch = query_index.numel()
        if kmax == 1:
            others = torch.empty(batch, 0, dtype=torch.int64, device=device)
        elif incoherent:
            draws = torch.randint(0, n - 1, (batch, kmax - 1), generator=generator, device=device)
            others = draws + (draws >= query_index[:, None]).to(torch.int64)  # skip the entry itself
        else:
            others = _nearest_others(matcher, keys[query_index], query_index, kmax)
        valid = others >= 0
        short_sets += int((~valid).any(dim=1).sum())
        # A missing neighbour (matcher padding) gets +1, the neutral element of min.
        neutral = torch.ones((), dtype=utilities.dtype, device=device)
        other_utilities = torch.where(valid, utilities[others.clamp(min=0)], neutral)
        set_utilities = torch.cat([utilities[query_index, None], other_utilities], dim=1).to(torch.int64)
        pessimistic = torch.cummin(set_utilities, dim=1).values  # (B, kmax): class of each prefix
        for row, value in enumerate((1, 0, -1)):
            class_counts[row] += (pessimistic == value).sum(dim=0)
    if short_sets:
        warnings.warn(
            f"coherence: the matcher returned fewer than {kmax} neighbours for {short_sets} of {n} entries; "
            "those sets were evaluated without the missing entries (increase nprobe)",
            RuntimeWarning,
            stacklevel=2,
        )
    counts = class_counts.tolist()
    rows = [(counts[0][k - 1] / n, counts[1][k - 1] / n, counts[2][k - 1] / n) for k in sizes]
    return _table(sizes, rows)


def _nearest_others(matcher, queries: torch.Tensor, query_index: torch.Tensor, kmax: int) -> torch.Tensor:
    """(B, kmax - 1) int64: the nearest other entries of each query, nearest first (-1 if missing)."""
    _, indices = matcher.search(queries, kmax)
    indices = torch.as_tensor(indices).to(query_index.device, torch.int64)
    is_self = indices == query_index[:, None]
    # Each row drops exactly one column: the entry itself, or the last result when the entry
    # lost the random tie-break among more than kmax exact duplicates.
    first_self = is_self & (torch.cumsum(is_self.to(torch.int64), dim=1) == 1)
    drop = first_self.clone()
    drop[:, -1] |= ~first_self.any(dim=1)
    return indices[~drop].view(indices.shape[0], kmax - 1)


def incoherent_analytic(p_pos: float, p_null: float, p_neg: float, set_sizes: Iterable[int] = range(1, 11)) -> dict:
    """Exact class fractions of sets of k independent random entries (docs/design.md §5).

    ``P+(k) = p_pos^k``, ``P0(k) = (p_pos + p_null)^k - p_pos^k``, ``P-(k) = 1 - (1 - p_neg)^k``.

    Args:
        p_pos, p_null, p_neg: class fractions of the memory (in [0, 1], summing to 1).
        set_sizes: the set sizes k.

    Returns:
        ``{"k", "positive", "null", "negative"}`` table of equal-length lists.

    Example:
        >>> incoherent_analytic(0.5, 0.25, 0.25, [2])["null"]
        [0.3125]
    """
    p_pos, p_null, p_neg = _check_fractions(p_pos, p_null, p_neg)
    sizes = _check_set_sizes(set_sizes)
    rows = [(p_pos**k, (p_pos + p_null) ** k - p_pos**k, 1.0 - (1.0 - p_neg) ** k) for k in sizes]
    return _table(sizes, rows)


def paper_pseudocode(p_pos: float, p_null: float, p_neg: float, set_sizes: Iterable[int] = range(1, 11)) -> dict:
    """The paper's section 4 pseudo-code, literally (for comparison only).

    ``r+(i) = r+(i-1)^2``, ``r0(i) = 2 r+(i-1) r0(i-1) + r0(i-1)^2``,
    ``r-(i) = 2 r+(i-1) r-(i-1) + 2 r0(i-1) r-(i-1) + r-(i-1)^2``, starting from the memory's
    fractions at i = 1. Squaring combines two sets of the previous size, so step i gives the
    incoherent fractions of sets of 2^(i-1) elements (``incoherent_analytic`` at k = 2^(i-1)),
    not of i elements; it agrees with :func:`incoherent_analytic` only for i = 1, 2.

    Returns:
        ``{"k", "positive", "null", "negative"}`` table, ``k`` holding the step numbers i.
    """
    r_pos, r_null, r_neg = _check_fractions(p_pos, p_null, p_neg)
    sizes = _check_set_sizes(set_sizes)
    values = {1: (r_pos, r_null, r_neg)}
    for i in range(2, max(sizes) + 1):
        values[i] = (
            r_pos * r_pos,
            2 * (r_pos * r_null) + r_null * r_null,
            2 * (r_pos * r_neg) + 2 * (r_null * r_neg) + r_neg * r_neg,
        )
        r_pos, r_null, r_neg = values[i]
    return _table(sizes, [values[i] for i in sizes])
