"""The matcher contract (:mod:`lazyq_torch.matchers`): :func:`check_matcher` and its scenarios.

``check_matcher(make)`` builds fresh matchers with ``make()`` and checks each scenario with
:func:`~lazyq_torch.testing.search.check_search_result`: the empty matcher, random data, many exact
ties, duplicate keys, tie-breaking, incremental adds, numpy inputs, ``reset``, the refusal of bad
input, ``len`` / ``replace`` / ``remove`` (or their refusal) and ``state_dict`` round trips.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.testing._asserts import raises_value_error, require
from lazyq_torch.testing.search import check_search_result


def _search(matcher: Any, queries: Any, k: int, **kwargs: Any) -> tuple[Tensor, Tensor]:
    result = matcher.search(queries, k, **kwargs)
    require(isinstance(result, tuple) and len(result) == 2, "search must return a (distances, indices) tuple")
    return result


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
    require(matcher.ntotal == 0, f"[empty] ntotal must be 0 before any add, got {matcher.ntotal}")
    require(matcher.dim is None, f"[empty] dim must be None before any add, got {matcher.dim}")
    empty_queries = rand(3, 5)
    distances, indices = _search(matcher, empty_queries, 4)
    check_search_result("empty", torch.zeros(0, 5), empty_queries, 4, distances, indices, exact=exact, p=p)

    # Random data, several k, padding.
    keys, queries = rand(64, 16), rand(9, 16)
    matcher = make()
    matcher.add(keys)
    require(
        matcher.ntotal == 64 and matcher.dim == 16,
        f"[random] expected ntotal 64, dim 16, got {matcher.ntotal}, {matcher.dim}",
    )
    for k in (1, 5, 64, 70):
        check_search_result("random", keys, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    check_search_result("one query", keys, queries[:1], 3, *_search(matcher, queries[:1], 3), exact=exact, p=p)
    distances, indices = _search(matcher, queries[:0], 3)
    require(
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
        require(bool(copy.all()), f"[duplicates] 20 identical keys must be the 20 nearest:\n{indices}")
    # An approximate matcher may miss the copies, but those it returns must agree exactly.
    first_copy = torch.where(copy, distances, torch.inf).amin(dim=1, keepdim=True)
    require(
        bool((distances[copy] == first_copy.expand_as(distances)[copy]).all()),
        f"[duplicates] identical keys must get bit-equal distances:\n{distances}\n{indices}",
    )

    _check_tie_break(make, device, generator, p, exact)

    # Incremental add continues the indices.
    matcher = make()
    for part in keys.split([10, 1, 53]):
        matcher.add(part)
    require(matcher.ntotal == 64, f"[incremental] ntotal must be 64 after adds of 10 + 1 + 53, got {matcher.ntotal}")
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
    require(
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
    require(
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
        require(len(matcher) == 40, f"[len] len(matcher) must be ntotal = 40, got {len(matcher)}")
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
                require(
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
    require(torch.equal(keys, added), "[replace] replace must never write into the tensors given to add")
    require(matcher.ntotal == 40, f"[replace] replace must keep ntotal (40), got {matcher.ntotal}")
    for k in (1, 3, 40, 45):
        check_search_result("replace", expected, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    if exact:  # a query equal to a replaced key finds it at distance 0 under its id
        distances, indices = _search(matcher, new[2:3], 1)
        require(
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
        raises_value_error(scenario, call, words)
    require(matcher.ntotal == 40, f"[refused] a refused replace or remove must keep ntotal (40), got {matcher.ntotal}")
    _same_search(
        "refused replace or remove", before, _search(matcher, queries, 5, generator=torch.Generator().manual_seed(3))
    )
    matcher.remove([])
    removed = [0, 5, 39, 6]
    matcher.remove(torch.tensor(removed, device=device))
    keep = torch.ones(40, dtype=torch.bool)
    keep[removed] = False
    expected = expected[keep.to(expected.device)]
    require(
        matcher.ntotal == 36 and matcher.dim == 6,
        f"[remove] expected ntotal 36, dim 6 after removing 4 of 40, got {matcher.ntotal}, {matcher.dim}",
    )
    for k in (1, 4, 36, 40):
        check_search_result("remove", expected, queries, k, *_search(matcher, queries, k), exact=exact, p=p)
    if exact:  # ids compact: the key at id 17 before (16 after ids 0, 5 and 6 went) is now id 14
        distances, indices = _search(matcher, new[2:3], 1)
        require(
            indices.cpu().tolist() == [[14]],
            f"[remove] ids must compact as numpy.delete: the old id 17 must be id 14, got {indices.tolist()}",
        )
    more = rand(3, 6)
    matcher.add(more)
    expected = torch.cat([expected, more])
    check_search_result("add after remove", expected, queries, 6, *_search(matcher, queries, 6), exact=exact, p=p)
    matcher.remove(range(matcher.ntotal))
    require(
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
            require(isinstance(name, str), f"[state] {where} has a key {name!r} that is not a string")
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
    require(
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
        raises_value_error(f"state: {scenario}", lambda bad=bad: target.load_state_dict(bad), words)
    require(target.ntotal == 10, f"[state] a refused state must leave the matcher unchanged, ntotal {target.ntotal}")
    _same_search("state refused", reference, _search(target, queries, 3, generator=torch.Generator().manual_seed(1)))

    empty = make().state_dict()
    _walk_state(empty, "empty state")
    target.load_state_dict(empty)
    require(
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
        require(
            bool((indices == torch.tensor([5, 6, 7])).all()),
            f"[tie-break index] ties must go to the lowest indices in index order (5, 6, 7), "
            f"got {indices[:3].tolist()}",
        )
        distances, indices = _search(matcher, queries[:1], 45)
        require(
            indices.cpu()[0, :40].tolist() == list(range(5, 45)),
            f"[tie-break index] rows must be ordered by (distance, index), got {indices[0].tolist()}",
        )
        return

    require(tie_break == "random", f"[tie-break] unknown tie_break {tie_break!r}")
    subsets = {tuple(sorted(row)) for row in indices.tolist()}
    require(len(subsets) > 1, f"[tie-break random] {n_queries} identical queries all got the same subset {subsets}")
    counts = torch.bincount(indices.flatten(), minlength=45)[5:]
    require(
        bool((counts > 0).all()),
        f"[tie-break random] every tied key must be chosen by some of {n_queries} queries; counts {counts.tolist()}",
    )
    # Expected 30 per key; a chi-square statistic above 150 has probability < 1e-15 (39 dof).
    expected = n_queries * k / 40
    chi_square = float(((counts - expected) ** 2 / expected).sum())
    require(
        chi_square < 150,
        f"[tie-break random] tied keys not chosen uniformly (chi-square {chi_square:.1f}): {counts.tolist()}",
    )
    require(
        len(set(indices[:, 0].tolist())) > 1 and not bool((indices[:, 1:] > indices[:, :-1]).all()),
        f"[tie-break random] entries of equal distance must appear in random order, not index order:\n{indices[:5]}",
    )

    first = _search(matcher, queries, k, generator=torch.Generator().manual_seed(7))
    second = _search(matcher, queries, k, generator=torch.Generator().manual_seed(7))
    other = _search(matcher, queries, k, generator=torch.Generator().manual_seed(8))
    require(torch.equal(first[1], second[1]), "[tie-break random] the same generator seed must give the same result")
    require(not torch.equal(first[1], other[1]), "[tie-break random] search must use the generator it is given")
    twin = make()
    twin.add(keys)
    rebuilt = make()
    rebuilt.add(keys)
    require(
        torch.equal(twin.search(queries, k)[1], rebuilt.search(queries, k)[1]),
        "[tie-break random] two matchers from make() (same seed) must give the same result",
    )
    # k = ntotal: nothing to choose, but equal distances must still come in random order.
    distances, indices = _search(matcher, queries[:50], 45)
    orders = {tuple(row[:40]) for row in indices.cpu().tolist()}
    require(len(orders) > 1, "[tie-break random] with k = N the tied entries must be shuffled per query")


def _check_errors(make: Callable[[], Any], device: torch.device, rand: Callable[..., Tensor]) -> None:
    matcher = make()
    matcher.add(rand(10, 4))
    bad_key, bad_query = rand(3, 4), rand(2, 4)
    raises_value_error("add with another D", lambda: matcher.add(rand(3, 5)), ["4"])
    raises_value_error("search with another D", lambda: matcher.search(rand(2, 5), 1), ["4"])
    raises_value_error("1-D keys", lambda: matcher.add(rand(4)))
    raises_value_error("3-D keys", lambda: matcher.add(rand(2, 3, 4)))
    raises_value_error("1-D queries", lambda: matcher.search(rand(4), 1))
    for value, name in ((float("nan"), "NaN"), (float("inf"), "inf"), (float("-inf"), "-inf")):
        key, query = bad_key.clone(), bad_query.clone()
        key[1, 2] = value
        query[0, 3] = value
        raises_value_error(f"{name} in keys", lambda key=key: matcher.add(key))
        raises_value_error(f"{name} in queries", lambda query=query: matcher.search(query, 1))
    require(matcher.ntotal == 10, f"[errors] a rejected add must not change ntotal (10), got {matcher.ntotal}")
    for k in (0, -1):
        raises_value_error(f"k = {k}", lambda k=k: matcher.search(bad_query, k), ["k"])
