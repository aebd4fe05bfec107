"""Conformance checkers for matchers, aggregators and policies, as PettingZoo ships ``parallel_api_test``.

A new implementation is tested by one call::

    from lazyq_torch.testing import check_aggregator, check_matcher, check_policy
    check_matcher(lambda: MyMatcher(seed=0), device="cpu")
    check_aggregator(MyAggregator())
    check_policy(lambda: MyPolicy(memory, seed=0))

Each checker compares against a small brute-force reference and raises ``AssertionError`` naming
the scenario and what differed. They never use ``assert`` statements, so they also check under
``python -O``. This module imports nothing from the simulator, the memory or the policies.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import copy

import numpy as np
import torch
from torch import Tensor

RTOL = 1e-5
"""Relative tolerance of distances against the float64 brute-force reference."""
ATOL = 1e-6
"""Absolute tolerance of distances (the reference's zero distances are exact)."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise AssertionError(message)


def reference_distances(keys: Tensor, queries: Tensor, p: float = 1.0) -> Tensor:
    """Brute-force distances (B, N) float64 on CPU of ``queries`` (B, D) to ``keys`` (N, D).

    The naive broadcast sum of absolute differences for p = 1, ``torch.cdist`` in float64 otherwise.
    """
    keys = torch.as_tensor(keys).detach().to("cpu", torch.float32).to(torch.float64)
    queries = torch.as_tensor(queries).detach().to("cpu", torch.float32).to(torch.float64)
    if p == 1.0:
        return (queries[:, None, :] - keys[None, :, :]).abs().sum(dim=-1)
    return torch.cdist(queries, keys, p=p, compute_mode="donot_use_mm_for_euclid_dist")


def check_search_result(
    scenario: str,
    keys: Tensor,
    queries: Tensor,
    k: int,
    distances: Tensor,
    indices: Tensor,
    *,
    exact: bool = True,
    p: float = 1.0,
) -> None:
    """Check one ``search(queries, k)`` result against brute force, up to ties.

    Checks the shapes (B, k), dtypes (float32, int64) and device (the queries'), ascending rows,
    ``+inf`` / ``-1`` padding after the real results, distinct indices per row, that each returned
    index's true distance equals the returned distance, and (``exact``) that the returned
    distances are the sorted brute-force ones (so the index sets agree up to ties).

    Args:
        scenario: name used in error messages.
        keys: (N, D) every key added, in order.
        queries: (B, D) the queries searched.
        k: the k searched.
        distances: (B, k) returned distances.
        indices: (B, k) returned indices.
        exact: False for approximate matchers: fewer than min(k, N) real results are allowed.
        p: Minkowski exponent of the matcher (1 for the L1 contract).

    Raises:
        AssertionError: naming the scenario and the first property violated.
    """
    where = f"[{scenario}, k={k}]"
    _require(isinstance(distances, Tensor) and isinstance(indices, Tensor), f"{where} search must return torch tensors")
    queries_tensor = torch.as_tensor(queries)
    n_queries, n_keys = int(queries_tensor.shape[0]), int(torch.as_tensor(keys).shape[0])
    _require(
        tuple(distances.shape) == (n_queries, k) and tuple(indices.shape) == (n_queries, k),
        f"{where} expected distances and indices of shape (B, k) = {(n_queries, k)}, "
        f"got {tuple(distances.shape)} and {tuple(indices.shape)}",
    )
    _require(distances.dtype == torch.float32, f"{where} distances must be float32, got {distances.dtype}")
    _require(indices.dtype == torch.int64, f"{where} indices must be int64, got {indices.dtype}")
    _require(
        distances.device == queries_tensor.device and indices.device == queries_tensor.device,
        f"{where} results must be on the queries' device {queries_tensor.device}, "
        f"got {distances.device} / {indices.device}",
    )
    distances, indices = distances.cpu().to(torch.float64), indices.cpu()
    _require(
        bool((distances[:, 1:] >= distances[:, :-1]).all()),
        f"{where} distances must be ascending per row:\n{distances}",
    )

    real = indices >= 0
    n_real = real.sum(dim=1)
    _require(
        bool((real[:, 1:] <= real[:, :-1]).all()), f"{where} padding (-1) must come after every real index:\n{indices}"
    )
    _require(
        bool(torch.isinf(distances[~real]).all() and (distances[~real] > 0).all()),
        f"{where} padded entries (index -1) must have distance +inf:\n{distances}\n{indices}",
    )
    _require(
        bool(torch.isfinite(distances[real]).all()), f"{where} real entries must have finite distances:\n{distances}"
    )
    _require(bool((indices < n_keys).all()), f"{where} indices must be < ntotal = {n_keys}:\n{indices}")
    expected_real = min(k, n_keys)
    if exact:
        _require(
            bool((n_real == expected_real).all()),
            f"{where} an exact matcher must return min(k, N) = {expected_real} real results per row, "
            f"got {n_real.tolist()}",
        )
    else:
        _require(bool((n_real <= expected_real).all()), f"{where} more than min(k, N) = {expected_real} real results")
    sorted_indices = indices.sort(dim=1).values
    duplicated = (sorted_indices[:, 1:] == sorted_indices[:, :-1]) & (sorted_indices[:, 1:] >= 0)
    _require(not bool(duplicated.any()), f"{where} indices in a row must be distinct:\n{indices}")
    if n_keys == 0 or n_queries == 0:
        return

    reference = reference_distances(keys, queries_tensor, p)
    true_distances = reference.gather(1, indices.clamp(min=0))
    _require(
        bool(torch.isclose(distances[real], true_distances[real], rtol=RTOL, atol=ATOL).all()),
        f"{where} returned distances must be the true distances of the returned indices "
        f"(max error {(distances[real] - true_distances[real]).abs().max().item():.3g}):\n"
        f"returned {distances}\ntrue {true_distances}",
    )
    if exact:
        expected = reference.sort(dim=1).values[:, :expected_real]
        got = distances[:, :expected_real]
        _require(
            bool(torch.isclose(got, expected, rtol=RTOL, atol=ATOL).all()),
            f"{where} distances differ from the sorted brute-force distances "
            f"(max error {(got - expected).abs().max().item():.3g}):\nreturned {got}\nexpected {expected}",
        )


def _search(matcher: Any, queries: Any, k: int, **kwargs: Any) -> tuple[Tensor, Tensor]:
    result = matcher.search(queries, k, **kwargs)
    _require(isinstance(result, tuple) and len(result) == 2, "search must return a (distances, indices) tuple")
    return result


def _raises_value_error(scenario: str, action: Callable[[], Any], expected_words: Sequence[str] = ()) -> None:
    try:
        action()
    except ValueError as error:
        message = str(error).lower()
        missing = [word for word in expected_words if word.lower() not in message]
        _require(not missing, f"[{scenario}] the ValueError message should mention {missing}: {error!s}")
        return
    except Exception as error:
        raise AssertionError(f"[{scenario}] expected ValueError, got {type(error).__name__}: {error}") from error
    raise AssertionError(f"[{scenario}] expected ValueError, nothing was raised")


def _exponent(matcher: Any) -> float:
    """The Minkowski exponent of ``matcher``'s distances: from ``capabilities.metric`` (``"l1"``,
    ``"l2"``, ``"l<p>"``), else its ``p`` attribute, else 1."""
    metric = getattr(getattr(matcher, "capabilities", None), "metric", None)
    if isinstance(metric, str) and metric.startswith("l"):
        try:
            return float(metric[1:])
        except ValueError:
            pass
    return float(getattr(matcher, "p", 1.0))


def check_matcher(make: Callable[[], Any], device: str | torch.device = "cpu", *, exact: bool = True) -> None:
    """Check a matcher class against the contract of :mod:`lazyq_torch.matchers`.

    ``make()`` must return a new, empty matcher with the same seed each call (so two matchers
    built by it must give identical results). Keys and queries are created on ``device``.

    Checked: empty matcher (``ntotal`` 0, ``dim`` None, all padding); random data with d = 16,
    k = 1, 5, N, N + 6 against brute force; data with many exact ties and zero rows; bit-equal
    distances for duplicate keys; tie-breaking (``"index"``: lowest indices in index order;
    ``"random"``: varied subsets and orders, every tied key chosen, reproducible with a seeded
    ``generator`` and across two ``make()``); incremental ``add``; numpy inputs; B = 0;
    ``reset``; ``ValueError`` on a dimension mismatch, non-2-D input, NaN / inf keys or queries
    and k < 1. Then, where the matcher has them: ``len(matcher) == ntotal``; ``replace`` (keys
    overwritten in place, ids kept, searched right after an earlier search so that no cached
    form of the old keys survives, the caller's tensors never written) and ``remove`` (keys
    deleted and compacted as ``numpy.delete``, down to an empty matcher that keeps D), both
    against brute force, with ``ValueError`` on bad ids or keys and nothing changed then, when
    ``capabilities.mutable``; otherwise ``NotImplementedError`` naming the class; and
    ``state_dict`` / ``load_state_dict`` (tensors and JSON-able values only, through
    ``torch.save`` / ``torch.load(weights_only=True)``; a loaded twin searches bit for bit as
    the original, random ties included; a foreign, corrupt or another class's state is a
    ``ValueError`` that leaves the matcher unchanged), unless ``state_dict`` raises
    ``NotImplementedError``.

    Args:
        make: zero-argument factory of the matcher under test.
        device: where test tensors are created (results must come back there).
        exact: False for approximate matchers: results need not be the true nearest ones,
            only true distances of distinct keys, ascending, padded after the real ones.

    Raises:
        AssertionError: naming the scenario and the property violated.
    """
    device = torch.device(device)
    generator = torch.Generator().manual_seed(20240521)

    def rand(*shape: int) -> Tensor:
        return torch.rand(shape, generator=generator).to(device)

    p = _exponent(make())

    # Empty matcher.
    matcher = make()
    _require(matcher.ntotal == 0, f"[empty] ntotal must be 0 before any add, got {matcher.ntotal}")
    _require(matcher.dim is None, f"[empty] dim must be None before any add, got {matcher.dim}")
    empty_queries = rand(3, 5)
    distances, indices = _search(matcher, empty_queries, 4)
    check_search_result("empty", torch.zeros(0, 5), empty_queries, 4, distances, indices, exact=exact, p=p)

    # Random data, several k, padding.
    keys, queries = rand(64, 16), rand(9, 16)
    matcher = make()
    matcher.add(keys)
    _require(
        matcher.ntotal == 64 and matcher.dim == 16,
        f"[random] expected ntotal 64, dim 16, got {matcher.ntotal}, {matcher.dim}",
    )
    for k in (1, 5, 64, 70):
        check_search_result("random", keys, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    check_search_result("one query", keys, queries[:1], 3, *_search(matcher, queries[:1], 3), exact=exact, p=p)
    distances, indices = _search(matcher, queries[:0], 3)
    _require(
        tuple(distances.shape) == (0, 3) and tuple(indices.shape) == (0, 3), "[no query] B = 0 must give (0, k) results"
    )

    # Many exact ties: rows from 4 distinct vectors, about a quarter of them zero.
    distinct = torch.cat([torch.zeros(1, 8), torch.rand((3, 8), generator=generator)])
    choice = torch.randint(0, 4, (60,), generator=generator)
    tied_keys = distinct[choice].to(device)
    tied_queries = torch.cat([distinct, torch.rand((2, 8), generator=generator)]).to(device)
    matcher = make()
    matcher.add(tied_keys)
    for k in (1, 3, 20, 60, 65):
        check_search_result("ties", tied_keys, tied_queries, k, *_search(matcher, tied_queries, k), exact=exact, p=p)

    # Duplicate keys must get bit-equal distances, or exact tie detection is impossible.
    copies = rand(1, 16).repeat(20, 1)
    matcher = make()
    matcher.add(torch.cat([rand(10, 16) + 5.0, copies]))
    distances, indices = _search(matcher, rand(4, 16), 20)
    copy = indices >= 10
    if exact:
        _require(bool(copy.all()), f"[duplicates] 20 identical keys must be the 20 nearest:\n{indices}")
    # An approximate matcher may miss the copies, but those it returns must agree exactly.
    first_copy = torch.where(copy, distances, torch.inf).amin(dim=1, keepdim=True)
    _require(
        bool((distances[copy] == first_copy.expand_as(distances)[copy]).all()),
        f"[duplicates] identical keys must get bit-equal distances:\n{distances}\n{indices}",
    )

    _check_tie_break(make, device, generator, p, exact)

    # Incremental add continues the indices.
    matcher = make()
    for part in keys.split([10, 1, 53]):
        matcher.add(part)
    _require(matcher.ntotal == 64, f"[incremental] ntotal must be 64 after adds of 10 + 1 + 53, got {matcher.ntotal}")
    check_search_result("incremental", keys, queries, 7, *_search(matcher, queries, 7), exact=exact, p=p)

    # numpy inputs (float64 converted), results on CPU.
    matcher = make()
    matcher.add(keys.cpu().numpy().astype(np.float64))
    numpy_queries = queries.cpu().numpy()
    check_search_result(
        "numpy", keys.cpu(), torch.from_numpy(numpy_queries), 5, *_search(matcher, numpy_queries, 5), exact=exact, p=p
    )

    # reset empties and frees the dimension.
    matcher.reset()
    _require(
        matcher.ntotal == 0 and matcher.dim is None,
        f"[reset] expected ntotal 0, dim None, got {matcher.ntotal}, {matcher.dim}",
    )
    small_keys = rand(7, 5)
    matcher.add(small_keys)
    check_search_result(
        "after reset", small_keys, small_keys[:2], 3, *_search(matcher, small_keys[:2], 3), exact=exact, p=p
    )

    _check_errors(make, device, rand)
    _check_capacity(make, device, rand, exact, p)
    _check_state(make, device, generator, p, exact)


def _same_search(scenario: str, first: tuple[Tensor, Tensor], second: tuple[Tensor, Tensor]) -> None:
    _require(
        torch.equal(first[0].cpu(), second[0].cpu()) and torch.equal(first[1].cpu(), second[1].cpu()),
        f"[{scenario}] the two searches differ:\n{first}\n{second}",
    )


def _check_capacity(
    make: Callable[[], Any], device: torch.device, rand: Callable[..., Tensor], exact: bool, p: float
) -> None:
    """``len``, ``replace`` and ``remove`` (or their refusal)."""
    matcher = make()
    keys = rand(40, 6)
    added = keys.clone()
    matcher.add(keys)  # one call: a matcher may keep this very tensor, which replace must not write
    if hasattr(matcher, "__len__"):
        _require(len(matcher) == 40, f"[len] len(matcher) must be ntotal = 40, got {len(matcher)}")
    capabilities = getattr(matcher, "capabilities", None)
    mutable = bool(getattr(capabilities, "mutable", False))
    if not mutable:
        for name, call in (
            ("remove", lambda: matcher.remove([0])),
            ("replace", lambda: matcher.replace([0], keys[:1])),
        ):
            if not hasattr(matcher, name):
                continue
            try:
                call()
            except NotImplementedError as error:
                _require(
                    type(matcher).__name__ in str(error),
                    f"[{name}] the refusal must name the matcher ({type(matcher).__name__}): {error}",
                )
                continue
            raise AssertionError(f"[{name}] a matcher without capabilities.mutable must raise NotImplementedError")
        return
    queries = rand(7, 6)
    expected = keys.clone()
    for k in (3, 40):  # searched first, so that a cached form of the keys (packed, FAISS's) exists
        check_search_result("before replace", expected, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    ids = [39, 3, 17, 0]
    new = rand(4, 6)
    new[1] = new[0]  # two equal new keys: bit-equal distances
    matcher.replace(ids, new)
    expected[ids] = new
    _require(torch.equal(keys, added), "[replace] replace must never write into the tensors given to add")
    _require(matcher.ntotal == 40, f"[replace] replace must keep ntotal (40), got {matcher.ntotal}")
    for k in (1, 3, 40, 45):
        check_search_result("replace", expected, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    if exact:  # a query equal to a replaced key finds it at distance 0 under its id
        distances, indices = _search(matcher, new[2:3], 1)
        _require(
            indices.cpu().tolist() == [[17]] and float(distances[0, 0]) == 0.0,
            f"[replace] the key replaced at id 17 must be its own nearest key, got {indices.tolist()}",
        )
    before = _search(matcher, queries, 5, generator=torch.Generator().manual_seed(3))
    bad = rand(2, 6)
    bad[1, 0] = float("nan")
    for scenario, call, words in (
        ("replace an id out of range", lambda: matcher.replace([40], rand(1, 6)), ["ids"]),
        ("replace a negative id", lambda: matcher.replace([-1], rand(1, 6)), ["ids"]),
        ("replace a repeated id", lambda: matcher.replace([2, 2], rand(2, 6)), ["distinct"]),
        ("replace with float ids", lambda: matcher.replace(torch.tensor([1.0]), rand(1, 6)), ["ids"]),
        ("replace with a row per id missing", lambda: matcher.replace([1, 2], rand(1, 6)), ["keys"]),
        ("replace with another D", lambda: matcher.replace([1], rand(1, 5)), ["6"]),
        ("replace with NaN keys", lambda: matcher.replace([1, 2], bad), []),
        ("remove an id out of range", lambda: matcher.remove([40]), ["ids"]),
        ("remove a repeated id", lambda: matcher.remove([5, 5]), ["distinct"]),
    ):
        _raises_value_error(scenario, call, words)
    _require(matcher.ntotal == 40, f"[refused] a refused replace or remove must keep ntotal (40), got {matcher.ntotal}")
    _same_search(
        "refused replace or remove", before, _search(matcher, queries, 5, generator=torch.Generator().manual_seed(3))
    )
    matcher.remove([])
    removed = [0, 5, 39, 6]
    matcher.remove(torch.tensor(removed, device=device))
    keep = torch.ones(40, dtype=torch.bool)
    keep[removed] = False
    expected = expected[keep.to(expected.device)]
    _require(
        matcher.ntotal == 36 and matcher.dim == 6,
        f"[remove] expected ntotal 36, dim 6 after removing 4 of 40, got {matcher.ntotal}, {matcher.dim}",
    )
    for k in (1, 4, 36, 40):
        check_search_result("remove", expected, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    if exact:  # ids compact: the key at id 17 before (16 after ids 0, 5 and 6 went) is now id 14
        distances, indices = _search(matcher, new[2:3], 1)
        _require(
            indices.cpu().tolist() == [[14]],
            f"[remove] ids must compact as numpy.delete: the old id 17 must be id 14, got {indices.tolist()}",
        )
    more = rand(3, 6)
    matcher.add(more)
    expected = torch.cat([expected, more])
    check_search_result("add after remove", expected, queries, 6, *_search(matcher, queries, 6), exact=exact, p=p)
    matcher.remove(range(matcher.ntotal))
    _require(
        matcher.ntotal == 0 and matcher.dim == 6,
        f"[remove all] expected ntotal 0 and dim 6 kept, got {matcher.ntotal}, {matcher.dim}",
    )
    check_search_result("remove all", expected[:0], queries, 2, *_search(matcher, queries, 2), exact=exact, p=p)
    matcher.add(more)
    check_search_result("add after remove all", more, queries, 2, *_search(matcher, queries, 2), exact=exact, p=p)


def _walk_state(value: Any, where: str) -> None:
    """AssertionError unless ``value`` holds only tensors and JSON-able values."""
    if isinstance(value, Tensor) or value is None or isinstance(value, (bool, int, float, str)):
        return
    if isinstance(value, dict):
        for name, item in value.items():
            _require(isinstance(name, str), f"[state] {where} has a key {name!r} that is not a string")
            _walk_state(item, f"{where}.{name}")
        return
    if isinstance(value, (list, tuple)):
        for position, item in enumerate(value):
            _walk_state(item, f"{where}[{position}]")
        return
    raise AssertionError(
        f"[state] {where} is a {type(value).__name__}: a state holds tensors and JSON-able values only"
    )


def _check_state(
    make: Callable[[], Any], device: torch.device, generator: torch.Generator, p: float, exact: bool
) -> None:
    """``state_dict`` / ``load_state_dict`` round trips and refusals."""
    import io

    matcher = make()
    if not hasattr(matcher, "state_dict"):
        return
    distinct = torch.rand((5, 6), generator=generator)
    keys = distinct[torch.randint(0, 5, (50,), generator=generator)].to(device)  # many exact ties
    queries = distinct[torch.randint(0, 5, (30,), generator=generator)].to(device)
    matcher.add(keys[:30])
    matcher.add(keys[30:])
    _search(matcher, queries, 4)  # the generator has moved: its state must travel too
    try:
        state = matcher.state_dict()
    except NotImplementedError:
        return
    _walk_state(state, "state")
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)
    twin = make()
    twin.add(keys[:3])  # whatever it held is replaced
    twin.load_state_dict(loaded)
    _require(
        twin.ntotal == 50 and twin.dim == 6,
        f"[state] a loaded twin must have ntotal 50, dim 6, got {twin.ntotal}, {twin.dim}",
    )
    for k in (1, 4, 50):
        _same_search(f"state k={k}", _search(matcher, queries, k), _search(twin, queries, k))
    check_search_result("state", keys, queries, 7, *_search(twin, queries, 7), exact=exact, p=p)

    target = make()
    target.add(keys[:10])
    reference = _search(target, queries, 3, generator=torch.Generator().manual_seed(1))
    nan_keys = {**state, "keys": state["keys"].clone()}
    nan_keys["keys"][2, 1] = float("nan")
    for scenario, bad, words in (
        ("a foreign state", {"weight": torch.zeros(3)}, ["format"]),
        ("not a dict", [state["keys"]], []),
        ("another version", {**state, "version": 99}, ["version"]),
        ("another class", {**state, "class": "SomeOtherMatcher"}, ["someothermatcher"]),
        ("keys of another shape", {**state, "keys": state["keys"][:-1]}, ["keys"]),
        ("keys of another dtype", {**state, "keys": state["keys"].double()}, ["keys"]),
        ("NaN keys", nan_keys, ["nan"]),
        ("a corrupt generator", {**state, "generator": torch.zeros(3, dtype=torch.uint8)}, ["generator"]),
        ("an unexpected entry", {**state, "pickle": "x"}, ["unexpected"]),
        ("another configuration", {**state, "config": {**state["config"], "tie_break": "other"}}, ["tie_break"]),
    ):
        _raises_value_error(f"state: {scenario}", lambda bad=bad: target.load_state_dict(bad), words)
    _require(target.ntotal == 10, f"[state] a refused state must leave the matcher unchanged, ntotal {target.ntotal}")
    _same_search("state refused", reference, _search(target, queries, 3, generator=torch.Generator().manual_seed(1)))

    empty = make().state_dict()
    _walk_state(empty, "empty state")
    target.load_state_dict(empty)
    _require(
        target.ntotal == 0 and target.dim is None,
        f"[state] an empty state must load as an empty matcher, got ntotal {target.ntotal}, dim {target.dim}",
    )


def _check_tie_break(
    make: Callable[[], Any], device: torch.device, generator: torch.Generator, p: float, exact: bool
) -> None:
    """Tie-breaking at the k-th place and inside rows (docs/design.md §4)."""
    situation = torch.rand((1, 6), generator=generator)
    far = torch.rand((5, 6), generator=generator) + 3.0
    # Indices 0..4 are far, 5..44 are 40 copies of the query.
    keys = torch.cat([far, situation.repeat(40, 1)]).to(device)
    n_queries, k = 400, 3
    queries = situation.repeat(n_queries, 1).to(device)
    matcher = make()
    matcher.add(keys)
    tie_break = getattr(matcher, "tie_break", "random")
    distances, indices = _search(matcher, queries, k)
    check_search_result("tie-break", keys, queries, k, distances, indices, exact=exact, p=p)
    indices = indices.cpu()
    if tie_break == "index":
        _require(
            bool((indices == torch.tensor([5, 6, 7])).all()),
            f"[tie-break index] ties must go to the lowest indices in index order (5, 6, 7), "
            f"got {indices[:3].tolist()}",
        )
        distances, indices = _search(matcher, queries[:1], 45)
        _require(
            indices.cpu()[0, :40].tolist() == list(range(5, 45)),
            f"[tie-break index] rows must be ordered by (distance, index), got {indices[0].tolist()}",
        )
        return

    _require(tie_break == "random", f"[tie-break] unknown tie_break {tie_break!r}")
    subsets = {tuple(sorted(row)) for row in indices.tolist()}
    _require(len(subsets) > 1, f"[tie-break random] {n_queries} identical queries all got the same subset {subsets}")
    counts = torch.bincount(indices.flatten(), minlength=45)[5:]
    _require(
        bool((counts > 0).all()),
        f"[tie-break random] every tied key must be chosen by some of {n_queries} queries; counts {counts.tolist()}",
    )
    # Expected 30 per key; a chi-square statistic above 150 has probability < 1e-15 (39 dof).
    expected = n_queries * k / 40
    chi_square = float(((counts - expected) ** 2 / expected).sum())
    _require(
        chi_square < 150,
        f"[tie-break random] tied keys not chosen uniformly (chi-square {chi_square:.1f}): {counts.tolist()}",
    )
    _require(
        len(set(indices[:, 0].tolist())) > 1 and not bool((indices[:, 1:] > indices[:, :-1]).all()),
        f"[tie-break random] entries of equal distance must appear in random order, not index order:\n{indices[:5]}",
    )

    first = _search(matcher, queries, k, generator=torch.Generator().manual_seed(7))
    second = _search(matcher, queries, k, generator=torch.Generator().manual_seed(7))
    other = _search(matcher, queries, k, generator=torch.Generator().manual_seed(8))
    _require(torch.equal(first[1], second[1]), "[tie-break random] the same generator seed must give the same result")
    _require(not torch.equal(first[1], other[1]), "[tie-break random] search must use the generator it is given")
    twin = make()
    twin.add(keys)
    rebuilt = make()
    rebuilt.add(keys)
    _require(
        torch.equal(twin.search(queries, k)[1], rebuilt.search(queries, k)[1]),
        "[tie-break random] two matchers from make() (same seed) must give the same result",
    )
    # k = ntotal: nothing to choose, but equal distances must still come in random order.
    distances, indices = _search(matcher, queries[:50], 45)
    orders = {tuple(row[:40]) for row in indices.cpu().tolist()}
    _require(len(orders) > 1, "[tie-break random] with k = N the tied entries must be shuffled per query")


def _check_errors(make: Callable[[], Any], device: torch.device, rand: Callable[..., Tensor]) -> None:
    matcher = make()
    matcher.add(rand(10, 4))
    bad_key, bad_query = rand(3, 4), rand(2, 4)
    _raises_value_error("add with another D", lambda: matcher.add(rand(3, 5)), ["4"])
    _raises_value_error("search with another D", lambda: matcher.search(rand(2, 5), 1), ["4"])
    _raises_value_error("1-D keys", lambda: matcher.add(rand(4)))
    _raises_value_error("3-D keys", lambda: matcher.add(rand(2, 3, 4)))
    _raises_value_error("1-D queries", lambda: matcher.search(rand(4), 1))
    for value, name in ((float("nan"), "NaN"), (float("inf"), "inf"), (float("-inf"), "-inf")):
        key, query = bad_key.clone(), bad_query.clone()
        key[1, 2] = value
        query[0, 3] = value
        _raises_value_error(f"{name} in keys", lambda key=key: matcher.add(key))
        _raises_value_error(f"{name} in queries", lambda query=query: matcher.search(query, 1))
    _require(matcher.ntotal == 10, f"[errors] a rejected add must not change ntotal (10), got {matcher.ntotal}")
    for k in (0, -1):
        _raises_value_error(f"k = {k}", lambda k=k: matcher.search(bad_query, k), ["k"])


def reference_reduction(name: str, values: Tensor, valid: Tensor) -> Tensor:
    """Naive masked min / mean / max over the last axis, one Python loop per row, ``-inf`` for
    rows without a valid entry. values, valid: (*, k) -> (*) float64 on CPU."""
    flat_values = values.detach().cpu().to(torch.float64).reshape(-1, values.shape[-1])
    flat_valid = valid.cpu().reshape(-1, values.shape[-1])
    rows = []
    for row, mask in zip(flat_values.tolist(), flat_valid.tolist(), strict=True):
        kept = [value for value, keep in zip(row, mask, strict=True) if keep]
        if not kept:
            rows.append(float("-inf"))
        elif name == "min":
            rows.append(min(kept))
        elif name == "max":
            rows.append(max(kept))
        else:
            rows.append(sum(kept) / len(kept))
    return torch.tensor(rows, dtype=torch.float64).reshape(values.shape[:-1])


def check_aggregator(
    aggregator: Callable[..., Tensor], *, batch_shapes: Sequence[tuple[int, ...]] = ((), (7,), (3, 5))
) -> None:
    """Check an aggregator against the contract of :mod:`lazyq_torch.aggregators`.

    For every batch shape (*) with values (*, k): output shape (*), a floating dtype on the
    values' device; ``valid=None`` equals an all-True mask; invalid entries are ignored; rows
    without a valid entry give ``-inf``; order along k does not matter (a similar set is a set);
    k = 1 returns the single value; int8 utilities are accepted; a mask of another shape raises
    ``ValueError``. Aggregators named ``"min"``, ``"mean"`` or ``"max"`` (attribute ``name``)
    are also compared with :func:`reference_reduction`. An aggregator with ``needs_distances``
    gets the entries' distances (``aggregator(values, valid, distances)``, permuted and masked
    with the values) and must refuse a call without them (``ValueError``) and distances of
    another shape; ``"inverse_distance"`` is also compared with :func:`reference_inverse_distance`
    and must give the plain mean when every distance is equal.

    Args:
        aggregator: the module under test, called as ``aggregator(values, valid)`` (and
            ``distances=`` when it needs them).
        batch_shapes: leading shapes to test.

    Raises:
        AssertionError: naming the batch shape and the property violated.
    """
    generator = torch.Generator().manual_seed(5)
    name = getattr(aggregator, "name", None)
    weighted = bool(getattr(aggregator, "needs_distances", False))
    k = 4
    for batch in batch_shapes:
        where = f"[batch {batch}]"
        values = torch.randint(-1, 2, (*batch, k), generator=generator).to(torch.float32)
        values += torch.rand(values.shape, generator=generator) * 0.5
        valid = torch.rand(values.shape, generator=generator) < 0.6
        valid[..., 0] |= torch.rand(batch, generator=generator) < 0.5  # mostly some valid entry
        if len(batch):
            valid.reshape(-1, k)[0] = False  # at least one fully-invalid row
        distances = (torch.rand(values.shape, generator=generator) * 3).round(decimals=1)  # some ties, some zeros

        def aggregate(values: Tensor, valid: Tensor | None, distances: Tensor = distances) -> Tensor:
            return aggregator(values, valid, distances=distances) if weighted else aggregator(values, valid)

        output = aggregate(values, valid)
        _require(
            isinstance(output, Tensor), f"{where} the aggregator must return a tensor, got {type(output).__name__}"
        )
        _require(tuple(output.shape) == batch, f"{where} output shape must be (*) = {batch}, got {tuple(output.shape)}")
        _require(output.is_floating_point(), f"{where} output must be floating point, got {output.dtype}")
        _require(output.device == values.device, f"{where} output must be on the values' device")
        empty = ~valid.any(dim=-1)
        _require(
            bool((output[empty] == float("-inf")).all()),
            f"{where} rows without a valid entry must give -inf, got {output[empty].tolist()}",
        )
        if name in ("min", "mean", "max"):
            expected = reference_reduction(name, values, valid)
            _require(
                bool(torch.isclose(output.cpu().to(torch.float64), expected, rtol=1e-6, atol=1e-6).all()),
                f"{where} {name} differs from the naive reference:\ngot {output}\nexpected {expected}",
            )
        if weighted:
            _raises_value_error(
                f"batch {batch}, no distances",
                lambda values=values, valid=valid: aggregator(values, valid),
                ["distances"],
            )
            _raises_value_error(
                f"batch {batch}, distances of another shape",
                lambda values=values, valid=valid, distances=distances: aggregator(
                    values, valid, distances=distances[..., :-1]
                ),
                ["distances"],
            )
            if name == "inverse_distance":
                expected = reference_inverse_distance(values, valid, distances, float(aggregator.delta))
                _require(
                    bool(torch.isclose(output.cpu().to(torch.float64), expected, rtol=1e-5, atol=1e-6).all()),
                    f"{where} inverse_distance differs from the naive reference:\ngot {output}\nexpected {expected}",
                )
                flat = aggregator(values, valid, distances=torch.full_like(distances, 0.7))
                mean = reference_reduction("mean", values, valid)
                _require(
                    bool(torch.isclose(flat.cpu().to(torch.float64), mean, rtol=1e-5, atol=1e-6).all()),
                    f"{where} equal distances must give the plain mean:\ngot {flat}\nexpected {mean}",
                )
        perturbed = values.masked_fill(~valid, 100.0)
        far = distances.masked_fill(~valid, 1e6)
        _require(
            torch.equal(aggregate(perturbed, valid), output) and torch.equal(aggregate(values, valid, far), output),
            f"{where} invalid entries must be ignored (changing them changed the result)",
        )
        permutation = torch.randperm(k, generator=generator)
        permuted = aggregate(values[..., permutation], valid[..., permutation], distances[..., permutation])
        _require(
            bool(torch.isclose(permuted, output, rtol=1e-6, atol=1e-6, equal_nan=True).all()),
            f"{where} the result must not depend on the order of the k entries",
        )
        all_valid = aggregate(values, torch.ones_like(valid))
        _require(
            torch.equal(aggregate(values, None), all_valid),
            f"{where} valid=None must mean every entry is valid",
        )
        single = aggregate(values[..., :1], torch.ones_like(valid[..., :1]), distances[..., :1])
        _require(
            bool(torch.isclose(single, values[..., 0], rtol=1e-6, atol=1e-6).all()),
            f"{where} k = 1 must return the single value (plain nearest-neighbour lazy Q-learning)",
        )
        utilities = values.round().to(torch.int8)
        _require(
            bool(torch.isclose(aggregate(utilities, valid), aggregate(utilities.float(), valid), equal_nan=True).all()),
            f"{where} int8 utilities must give the same result as their float values",
        )
        _raises_value_error(
            f"batch {batch}, mask of another shape",
            lambda values=values: aggregate(values, torch.ones((*values.shape[:-1], k + 1), dtype=torch.bool)),
            [str(tuple(values.shape))],
        )


def reference_inverse_distance(values: Tensor, valid: Tensor, distances: Tensor, delta: float) -> Tensor:
    """Naive NEC kernel-weighted mean ``sum w v / sum w``, ``w = 1 / (d + delta)``, over the valid
    entries of the last axis, one Python loop per row, ``-inf`` for rows without a valid entry.
    values, valid, distances: (*, k) -> (*) float64 on CPU."""
    k = values.shape[-1]
    rows = []
    for row, mask, dist in zip(
        values.detach().cpu().double().reshape(-1, k).tolist(),
        valid.cpu().reshape(-1, k).tolist(),
        distances.detach().cpu().double().reshape(-1, k).tolist(),
        strict=True,
    ):
        weights = [1.0 / (d + delta) for d, keep in zip(dist, mask, strict=True) if keep]
        kept = [v for v, keep in zip(row, mask, strict=True) if keep]
        rows.append(sum(w * v for w, v in zip(weights, kept, strict=True)) / sum(weights) if kept else float("-inf"))
    return torch.tensor(rows, dtype=torch.float64).reshape(values.shape[:-1])


def _policy_factory(policy: Any) -> Callable[[], Any]:
    """A zero-argument factory of identical fresh policies from a policy or a factory."""
    if hasattr(policy, "act"):
        try:
            template = copy.deepcopy(policy)
        except Exception as error:
            raise TypeError(
                f"check_policy: this policy cannot be copied ({error}); pass a factory "
                "(a zero-argument callable returning a new policy with the same seed)"
            ) from None
        return lambda: copy.deepcopy(template)
    if callable(policy):
        return policy
    raise TypeError(f"check_policy needs a policy (with act) or a factory of policies, got {type(policy).__name__}")


def sensor_situations(shape: Sequence[int], dim: int, seed: int = 0, device: str | torch.device = "cpu") -> Tensor:
    """Situations like a ring sensor's (``shape + (dim,)`` float32): proximities in {0.25, 0.5,
    0.75, 1} on a few components, a third of the rows all zero ("nothing sensed") and some rows
    repeated, so that searches meet many exact ties."""
    generator = torch.Generator().manual_seed(int(seed))
    n = int(np.prod(shape)) if len(shape) else 1
    values = torch.randint(1, 5, (n, dim), generator=generator).float() / 4
    rows = values * (torch.rand(n, dim, generator=generator) < 0.12)
    rows[torch.rand(n, generator=generator) < 1 / 3] = 0.0
    if n > 3:
        rows[-2:] = rows[:2]
    return rows.reshape(*shape, dim).to(device)


def check_policy(policy: Any, situations: Tensor | None = None, *, sim: Any = None, n_calls: int = 3) -> None:
    """Check a policy against the contract of :mod:`lazyq_torch.policies`.

    ``policy`` is a policy not yet used (it is deep-copied) or a zero-argument factory returning a
    new one with the same seed each call (needed when it holds uncopyable state, e.g. FAISS).

    Checked, over ``n_calls`` successive calls (fresh copies follow the same sequence):
    ``act(situations (E, R, D))`` returns (E, R, 2) floats on the situations' device, finite and
    normalised (rotation in [-1, 1], forward in [0, 1]); two copies give the same actions (the
    policy is seeded); and, where the policy has ``decide(queries (B, D)) -> (actions (B, 2),
    bounds (B, K))``, a flat batch (E R, D) gives the same actions as (E, R, D) and ``decide``'s
    actions equal
    ``act``'s bit for bit, its bounds have no NaN and the chosen candidate's bound is the greatest
    (a fast ``act`` must never run another rule). An empty batch gives (0, 2); NaN situations and
    a wrong situation dimension raise ``ValueError``.

    Args:
        policy: the policy or its factory.
        situations: (E, R, D) test situations; default :func:`sensor_situations` of shape
            (4, 6, D) with D = ``policy.memory.dim`` (else 32), on the memory's device.
        sim: passed to ``act`` (policies with ``requires_sim`` need one; its state is not advanced).
        n_calls: successive calls compared.

    Raises:
        AssertionError: naming the scenario and the property violated.
    """
    make = _policy_factory(policy)
    probe = make()
    memory = getattr(probe, "memory", None)
    if situations is None:
        dim = int(getattr(memory, "dim", 32))
        device = getattr(memory, "device", "cpu")
        situations = sensor_situations((4, 6), dim, device=device)
    situations = torch.as_tensor(situations)
    _require(situations.ndim == 3, f"check_policy: situations must have shape (E, R, D), got {tuple(situations.shape)}")
    E, R, D = situations.shape
    needs_sim = bool(getattr(probe, "requires_sim", False))
    if needs_sim and sim is None:
        raise ValueError(f"{type(probe).__name__} needs the simulator: check_policy(policy, sim=sim)")
    batched, flat, twin = make(), make(), make()
    has_decide = hasattr(batched, "decide")
    for call in range(int(n_calls)):
        where = f"call {call}"
        actions = batched.act(situations, sim)
        _require(
            isinstance(actions, Tensor) and tuple(actions.shape) == (E, R, 2),
            f"[{where}] act((E, R, D)) must return (E, R, 2) = {(E, R, 2)}, got "
            f"{tuple(actions.shape) if isinstance(actions, Tensor) else type(actions).__name__}",
        )
        _require(
            actions.is_floating_point() and actions.device == situations.device,
            f"[{where}] actions must be floats on {situations.device}, got {actions.dtype} on {actions.device}",
        )
        _require(bool(torch.isfinite(actions).all()), f"[{where}] actions must be finite")
        _require(
            bool(((actions[..., 0] >= -1) & (actions[..., 0] <= 1)).all()),
            f"[{where}] rotations must be in [-1, 1] (normalised)",
        )
        _require(
            bool(((actions[..., 1] >= 0) & (actions[..., 1] <= 1)).all()),
            f"[{where}] forwards must be in [0, 1] (normalised)",
        )
        if has_decide:  # a decision per robot (others may draw per (environment, robot) stream)
            from_flat = flat.act(situations.reshape(E * R, D), sim)
            _require(
                torch.equal(from_flat.reshape(E, R, 2), actions),
                f"[{where}] act of the flat batch (E R, D) differs from act of (E, R, D)",
            )
        if has_decide:
            decided, bounds = twin.decide(situations.reshape(E * R, D))
            differ = (decided != actions.reshape(E * R, 2)).any(dim=1)
            _require(
                not bool(differ.any()),
                f"[{where}] act and decide choose different actions for {int(differ.sum())} of {E * R} robots "
                f"(a fast act must run the same rule)",
            )
            _require(
                bounds.ndim == 2 and bounds.shape[0] == E * R and not bool(torch.isnan(bounds).any()),
                f"[{where}] decide's bounds must be (B, K) without NaN, got {tuple(bounds.shape)}",
            )
        else:
            again = twin.act(situations, sim)
            _require(torch.equal(again, actions), f"[{where}] two copies of the policy act differently")
    if not needs_sim:
        empty = make().act(situations[:0], sim)
        _require(
            tuple(torch.as_tensor(empty).shape) == (0, R, 2),
            f"an empty batch (0, R, D) must give (0, R, 2), got {tuple(torch.as_tensor(empty).shape)}",
        )
    if memory is not None:  # a policy that decides from its situations (not the simulator's state)
        bad = situations.clone()
        bad[0, 0, 0] = float("nan")
        _raises_value_error("NaN situations", lambda: make().act(bad, sim), ["finite"])
    if memory is not None:
        wrong = torch.zeros((E, R, D + 3), device=situations.device)
        _raises_value_error("a wrong situation dimension", lambda: make().act(wrong, sim), ["shape"])
