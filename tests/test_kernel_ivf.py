"""KernelIVFMatcher: exactness at nprobe >= nlist, recall, per-row determinism, padding, adds
after training, the torch fallback (docs/design.md §4, §7, §8)."""

from __future__ import annotations

import re

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.matchers import (
    CdistMatcher,
    FaissIVFMatcher,
    KernelIVFMatcher,
    kernel_ivf,
    kernels,
    load_matcher,
    make_matcher,
)
from lazyq_torch.testing import check_matcher, check_search_result

needs_kernels = pytest.mark.skipif(not kernel_ivf.available(), reason=f"no compiled kernels: {native.failure()}")


def tied_data(n_keys: int, n_queries: int, dim: int = 8, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys with many exact duplicates (a third zero rows, the rest on a coarse grid), and queries
    drawn the same way plus copies of keys."""
    generator = torch.Generator().manual_seed(seed)

    def draw(rows: int) -> torch.Tensor:
        values = torch.randint(0, 3, (rows, dim), generator=generator).float() / 2
        values[torch.rand(rows, generator=generator) < 1 / 3] = 0
        return values

    keys = draw(n_keys)
    queries = torch.cat([draw(n_queries - n_queries // 2), keys[: n_queries // 2]])
    return keys, queries


def clustered_data(n_keys: int, n_queries: int, dim: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys around 40 random centres, queries drawn the same way."""
    generator = torch.Generator().manual_seed(seed)
    centres = torch.rand((40, dim), generator=generator) * 10

    def draw(rows: int) -> torch.Tensor:
        noise = torch.rand((rows, dim), generator=generator)
        return centres[torch.randint(0, 40, (rows,), generator=generator)] + noise

    return draw(n_keys), draw(n_queries)


def raw_pair(nlist: int, nprobe: int, keys: torch.Tensor, **kw) -> KernelIVFMatcher:
    matcher = KernelIVFMatcher(nlist, nprobe, min_points_per_list=4, n_threads=1, **kw)
    matcher.add(keys)
    return matcher


# --- exactness ----------------------------------------------------------------------------------


@needs_kernels
@pytest.mark.parametrize("width", [1, 5, 11, 40, 300, 1999, 2000, 2010])
def test_nprobe_at_least_nlist_equals_the_kernel_cdist_raw_results(width):
    keys, queries = tied_data(2000, 60)
    exact = CdistMatcher(kernel=True, n_threads=1)
    exact.add(keys)
    expected = exact._search_raw(queries, width)
    for nprobe in (16, 40):  # nprobe = nlist and nprobe > nlist
        matcher = raw_pair(16, nprobe, keys)
        got = matcher._search_raw(queries, width)
        assert matcher.effective_nprobe == matcher.effective_nlist
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_conformance_when_exact(tie_break):
    check_matcher(lambda: KernelIVFMatcher(6, 6, min_points_per_list=4, n_threads=1, tie_break=tie_break, seed=1))


def test_conformance_with_kmeans_training():
    check_matcher(lambda: KernelIVFMatcher(8, 2, min_points_per_list=4, kmeans_iters=3, n_threads=1), exact=False)


def test_rows_are_the_exact_top_k_of_the_probed_lists():
    keys, queries = clustered_data(3000, 50)
    matcher = raw_pair(32, 3, keys)
    distances, indices = matcher._search_raw(queries, 12)
    probes = matcher._nearest_lists(queries, 3)
    for row in range(queries.shape[0]):
        candidates = torch.isin(matcher.lists, probes[row]).nonzero().squeeze(1)
        reference = kernels.reference_l1_topk(queries[row : row + 1], keys[candidates], 12)
        assert torch.equal(distances[row], reference[0][0])
        assert torch.equal(indices[row], candidates[reference[1][0]])


# --- approximate quality ------------------------------------------------------------------------


def test_recall_on_clustered_data():
    keys, queries = clustered_data(6000, 300)
    matcher = KernelIVFMatcher(64, 6, n_threads=1)
    matcher.add(keys)
    distances, _ = matcher.search(queries, 10)
    true_kth = kernels.reference_l1_topk(queries, keys, 10)[0][:, 9:10]
    recall = float((distances <= true_kth * (1 + 1e-6)).float().mean())
    assert (matcher.effective_nlist, matcher.effective_nprobe) == (64, 6)
    assert recall >= 0.9, recall


# --- the contract of _search_raw ----------------------------------------------------------------


@pytest.mark.parametrize("data", [tied_data, clustered_data])
def test_rows_do_not_depend_on_the_batch_or_the_width(data):
    keys, queries = data(2500, 90)
    matcher = raw_pair(24, 3, keys)
    whole = matcher._search_raw(queries, 300)
    for split in (1, 7, 50):
        parts = [matcher._search_raw(queries[start : start + split], 300) for start in range(0, 90, split)]
        assert torch.equal(torch.cat([p[0] for p in parts]), whole[0])
        assert torch.equal(torch.cat([p[1] for p in parts]), whole[1])
    for width in (1, 11, 256):  # a narrower search is a prefix of a wider one: rows are canonical
        narrow = matcher._search_raw(queries, width)
        assert torch.equal(narrow[0], whole[0][:, :width]) and torch.equal(narrow[1], whole[1][:, :width])


@needs_kernels
@pytest.mark.parametrize("zero_columns", [False, True], ids=["mixed", "zero columns"])
@pytest.mark.parametrize("nprobe", [3, 16])
def test_sparse_and_dense_layouts_give_the_same_rows(monkeypatch, nprobe, zero_columns):
    keys, queries = tied_data(2500, 60)
    keys[::5, 2] = -0.0  # a negative zero is a zero of the sparse layout
    if zero_columns:  # components no key has (a ring no one senses): the sparse scan skips their expands
        keys[:, 3:6] = 0.0
        keys[::7, 1] = -0.0
    assert kernel_ivf.SPARSE_MIN_ZERO_FRACTION <= float((keys == 0).float().mean())
    results = {}
    for fraction in (0.0, 1.1):  # every layout sparse, then every layout dense
        monkeypatch.setattr(kernel_ivf, "SPARSE_MIN_ZERO_FRACTION", fraction)
        matcher = raw_pair(16, nprobe, keys)
        results[fraction] = [matcher._search_raw(queries, width) for width in (1, 11, 400)]
        assert matcher.sparse == (fraction == 0.0)
    for sparse, dense in zip(results[0.0], results[1.1]):
        assert torch.equal(sparse[0], dense[0]) and torch.equal(sparse[1], dense[1])
    monkeypatch.undo()
    dense_keys, _ = clustered_data(500, 1)
    matcher = raw_pair(4, 2, dense_keys)
    matcher.search(dense_keys[:1], 1)
    assert matcher.sparse is False


@needs_kernels
def test_thread_split_gives_the_same_rows(monkeypatch):
    keys, queries = tied_data(3000, 70)
    one = raw_pair(16, 4, keys)._search_raw(queries, 20)
    monkeypatch.setattr(kernel_ivf, "_SMALL_WORK", 1)
    matcher = KernelIVFMatcher(16, 4, min_points_per_list=4, n_threads=3)
    matcher.add(keys)
    three = matcher._search_raw(queries, 20)
    assert torch.equal(one[0], three[0]) and torch.equal(one[1], three[1])


def test_pads_when_k_exceeds_the_keys():
    keys, queries = clustered_data(200, 5)
    matcher = raw_pair(8, 2, keys)
    distances, indices = matcher.search(queries, 250)
    check_search_result("pad", keys, queries, 250, distances, indices, exact=False)
    real = (indices >= 0).sum(dim=1)
    probes = matcher._nearest_lists(queries, 2)
    expected = torch.bincount(matcher.lists, minlength=8)[probes].sum(dim=1)
    assert torch.equal(real, expected)  # every key of the probed lists, then padding
    assert bool(torch.isinf(distances[indices < 0]).all())
    exact = raw_pair(8, 8, keys)
    check_search_result("pad exact", keys, queries, 250, *exact.search(queries, 250))


# --- training and adds --------------------------------------------------------------------------


def test_lazy_training_and_adds_after_it():
    keys, queries = clustered_data(1000, 40)
    matcher = KernelIVFMatcher(8, 2, min_points_per_list=50, n_threads=1, tie_break="index")
    matcher.add(keys[:399])
    assert matcher.effective_nlist is None  # 399 < 8 * 50: still buffered
    matcher.add(keys[399:400])
    assert (matcher.effective_nlist, matcher.effective_nprobe) == (8, 2)
    centroids = matcher.centroids.clone()
    matcher.search(queries, 5)
    matcher.add(keys[400:])
    assert matcher.ntotal == 1000 and torch.equal(matcher.centroids, centroids)  # trained once
    assert torch.equal(matcher.lists, matcher._nearest_lists(keys, 1)[:, 0])  # new keys in their nearest list
    distances, indices = matcher.search(queries, 5)
    check_search_result("after adds", keys, queries, 5, distances, indices, exact=False)
    assert bool((indices >= 400).any())  # later keys are found
    # The same as a matcher trained on the same first 400 keys and given the rest at once.
    same = KernelIVFMatcher(8, 2, min_points_per_list=50, n_threads=1, tie_break="index")
    same.add(keys[:400])
    same.add(keys[400:])
    assert torch.equal(same.search(queries, 5)[1], indices)
    matcher.reset()
    assert matcher.effective_nlist is None and matcher.ntotal == 0 and matcher.dim is None


def test_few_keys_reduce_nlist():
    keys, queries = clustered_data(100, 5)
    matcher = KernelIVFMatcher(64, 64)
    matcher.add(keys)
    check_search_result("few keys", keys, queries, 8, *matcher.search(queries, 8))
    assert (matcher.effective_nlist, matcher.effective_nprobe) == (2, 2)  # 100 // 39 lists


def test_duplicate_keys_give_distinct_centroids():
    """A memory of few distinct situations: lists are made from distinct rows only."""
    keys = torch.zeros(400, 4)
    keys[::4] = 1.0
    matcher = KernelIVFMatcher(8, 1, min_points_per_list=4)
    matcher.add(keys)
    distances, indices = matcher.search(keys[:2], 3)
    assert matcher.effective_nlist == 2
    assert bool((distances == 0).all()) and bool((indices >= 0).all())


def test_keys_and_queries_on_another_device_come_back_there(device):
    keys, queries = clustered_data(300, 6)
    matcher = raw_pair(4, 4, keys.to(device))
    distances, indices = matcher.search(queries.to(device), 3)
    check_search_result("device", keys.to(device), queries.to(device), 3, distances, indices)


def test_make_matcher_and_validation():
    assert isinstance(make_matcher("kernel_ivf", nlist=3, nprobe=2, seed=1), KernelIVFMatcher)
    for bad in ({"nlist": 0}, {"nprobe": 0}, {"kmeans_iters": -1}, {"n_threads": 0}, {"min_points_per_list": 0}):
        with pytest.raises(ValueError):
            KernelIVFMatcher(**bad)
    assert "nlist=3, nprobe=2" in repr(KernelIVFMatcher(3, 2))


def test_sizes_are_integers_and_every_setting_that_changes_results_is_saved():
    for matcher_class in (KernelIVFMatcher, FaissIVFMatcher):
        for bad in (2.5, True, "8", 0):
            with pytest.raises(ValueError, match=f"^nlist must be an integer >= 1, got {re.escape(repr(bad))}$"):
                matcher_class(bad, 2)
    capabilities = KernelIVFMatcher(4, 2).capabilities
    assert (capabilities.engine, capabilities.exact, capabilities.delegate, capabilities.mutable) == (
        "kernel",
        False,
        False,
        False,
    )
    settings = {"min_points_per_list": 5, "train_points_per_list": 7, "kmeans_iters": 2, "seed": 3}
    matcher = KernelIVFMatcher(6, 3, **settings)
    keys, queries = tied_data(200, 10)
    matcher.add(keys)
    found = matcher.search(queries, 4)
    twin = load_matcher(matcher.state_dict())
    assert {name: getattr(twin, name) for name in settings} == settings
    assert (twin.nlist, twin.nprobe) == (6, 3)
    assert all(torch.equal(a, b) for a, b in zip(twin.search(queries, 4), matcher.search(queries, 4)))
    assert found[0].shape == (10, 4)


# --- without the compiled kernels ---------------------------------------------------------------


@needs_kernels
@pytest.mark.parametrize("width", [1, 11, 700])
def test_torch_fallback_gives_the_same_results(width):
    keys, queries = tied_data(1500, 40)
    fast = raw_pair(12, 3, keys)
    expected = fast._search_raw(queries, width)
    native.set_enabled(False)
    try:
        slow = raw_pair(12, 3, keys)
        assert not kernel_ivf.available()
        got = slow._search_raw(queries, width)
        assert torch.equal(slow.centroids, fast.centroids) and torch.equal(slow.lists, fast.lists)
    finally:
        native.set_enabled(True)
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


def test_fallback_passes_the_conformance_checker(kernels_off):
    check_matcher(lambda: KernelIVFMatcher(4, 4, min_points_per_list=4, n_threads=1))
    check_matcher(lambda: KernelIVFMatcher(8, 2, min_points_per_list=4, n_threads=1), exact=False)


def test_docstring_examples():
    import doctest

    failures, attempted = doctest.testmod(kernel_ivf)
    assert attempted > 0 and failures == 0


@needs_kernels
def test_sparse_expand_of_every_half_mask(monkeypatch):
    # One list of 16 blocks of 16 keys in index order, 16 components: component j of block b has
    # the nonzero lanes t = 16 b + j in its low half and 167 t + 89 (mod 256) in its high half, so
    # each half of a 16-lane mask takes all 256 bit patterns; the values are all distinct.
    t = torch.arange(256)
    low, high = t, (167 * t + 89) % 256
    bits = torch.arange(8)
    masks = torch.cat([(low[:, None] >> bits) & 1, (high[:, None] >> bits) & 1], dim=1)  # (b 16 + j, lane)
    nonzero = masks.view(16, 16, 16).permute(0, 2, 1).reshape(256, 16).bool()  # (key, component)
    keys = (torch.arange(1, 257 * 16 + 1, dtype=torch.float32)[: 256 * 16].view(256, 16) / 64) * nonzero
    queries = torch.rand((9, 16), generator=torch.Generator().manual_seed(0)) * 40
    results = {}
    for fraction in (0.0, 1.1):
        monkeypatch.setattr(kernel_ivf, "SPARSE_MIN_ZERO_FRACTION", fraction)
        matcher = raw_pair(1, 1, keys)
        results[fraction] = matcher._search_raw(queries, 256)
        assert matcher.sparse == (fraction == 0.0)
    assert torch.equal(results[0.0][0], results[1.1][0]) and torch.equal(results[0.0][1], results[1.1][1])
    exact = (queries[:, None, :] - keys[results[0.0][1]]).abs().sum(-1)
    assert torch.allclose(results[0.0][0], exact)
