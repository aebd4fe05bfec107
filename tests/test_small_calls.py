"""The per-call path of the exact CPU searches (issue 18, item 3): the C tie flags, the block
columns computed once and every matcher's one-call small search give exactly what the general
path gives (results, generator state, errors)."""

from __future__ import annotations

import pytest
import torch

from lazyq_torch.matchers import CdistMatcher, kernel_ties, kernels, make_matcher
from lazyq_torch.matchers import cdist as cdist_module
from lazyq_torch.matchers import ties as ties_module
from lazyq_torch.matchers.ties import draw_tie_seeds, search_with_ties

pytestmark = pytest.mark.skipif(not kernels.available(), reason="the compiled kernels do not build here")


def tied_rows(n_rows: int, width: int, seed: int) -> torch.Tensor:
    """Ascending rows with planted equal runs, boundary ties and +inf padding."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.randint(0, 6, (n_rows, width), generator=g).float().sort(dim=1).values
    rows[torch.rand(n_rows, generator=g) < 0.3] = torch.rand(width, generator=g).sort().values  # no ties
    pad = torch.randint(0, width + 1, (n_rows,), generator=g)
    rows[torch.arange(width)[None, :] >= pad[:, None]] = float("inf")
    return rows.contiguous()


@pytest.mark.parametrize("k, width", [(1, 2), (5, 6), (5, 5), (8, 3)])
def test_tie_flags_are_the_torch_tests(k, width):
    d = tied_rows(400, width, seed=k * 10 + width)
    count, flags = kernel_ties.tie_flags(d, min(k, width))
    kk = min(k, width)
    runs = ((d[:, 1:kk] == d[:, : kk - 1]) & torch.isfinite(d[:, 1:kk])).any(dim=1)
    boundary = (
        (d[:, kk] == d[:, kk - 1]) & torch.isfinite(d[:, kk - 1]) if width > k else torch.zeros(400, dtype=torch.bool)
    )
    assert torch.equal((flags & 1).bool(), runs) and torch.equal((flags & 2).bool(), boundary)
    assert count == int((runs | boundary).sum()) and 0 < count < 400


@pytest.mark.parametrize("sparse", [True, False])
def test_block_columns_given_once_give_the_same_search(sparse):
    g = torch.Generator().manual_seed(1)
    keys = torch.rand(700, 32, generator=g)
    if sparse:
        keys[torch.rand(700, 32, generator=g) < 0.99] = 0.0
    queries = keys[torch.randint(0, 700, (37,), generator=g)] + (torch.rand(37, 32, generator=g) < 0.1).float()
    packed = kernels.pack(keys)
    columns = kernels.sparse_columns(packed)
    assert (columns is not None) == sparse
    found = kernels.l1_topk(queries, packed, 700, 12)
    for given in (columns, None):
        assert all(torch.equal(a, b) for a, b in zip(kernels.l1_topk(queries, packed, 700, 12, columns=given), found))
    reference = kernels.reference_l1_topk(queries, keys, 12)
    assert torch.equal(found[1], reference[1]) and torch.equal(found[0], reference[0])


@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("k", [1, 4, 30])
@pytest.mark.parametrize("name", ["kernel", "cdist"])  # overflowed distances: -1 padding, or real ids
def test_the_c_flags_path_equals_the_torch_path(monkeypatch, tie_break, k, name):
    """search_with_ties with the C flags (CPU) == with the torch expressions (as on an accelerator)."""
    g = torch.Generator().manual_seed(k)
    keys = torch.randint(0, 3, (500, 8), generator=g).float()  # many exact ties
    overflowing = torch.full((3, 8), 3e38)  # every distance +inf: equal, but not a tie to break
    queries = torch.cat([keys[:20], torch.randint(0, 3, (20, 8), generator=g).float(), torch.rand(10, 8, generator=g)])
    queries = torch.cat([queries, overflowing])
    matcher = make_matcher(name, tie_break=tie_break)
    matcher.add(keys)

    def run():
        return search_with_ties(
            matcher._search_raw, queries, k, 500, tie_break=tie_break, generator=torch.Generator().manual_seed(7)
        )

    fast = run()
    monkeypatch.setattr(ties_module, "_tie_flags", lambda distances, k: (-1, None))  # as on an accelerator
    slow = run()
    assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])
    assert k == 1 or (fast[0][:, 1:] == fast[0][:, :-1]).any()  # the data did have ties to break


def _select_ties_few(distances, width, tie_break, seeds, rows):
    """C ``lq_select_ties_few`` as FAISS flat's small search calls it: "index" in one pass;
    "random" first without the seeds (rows whose result needs no tie key), then with them (the
    marked rows), and checked equal to one pass with the seeds given. Returns (status, d, i)."""
    lib = kernels.library()
    n_rows, n_keys = distances.shape
    seed_buffer = torch.tensor(list(seeds), dtype=torch.int64)

    def call(mode, out_d, out_i):
        return lib.lq_select_ties_few(
            distances.data_ptr(),
            n_rows,
            n_keys,
            width,
            mode,
            seed_buffer.data_ptr() if mode >= 2 else None,
            rows.data_ptr(),
            out_d.data_ptr(),
            out_i.data_ptr(),
        )

    out_d, out_i = torch.empty(n_rows, width), torch.empty((n_rows, width), dtype=torch.int64)
    if tie_break == "index":
        return call(0, out_d, out_i), out_d, out_i
    status = call(1, out_d, out_i)
    if status > 0:
        assert 0 < status <= n_rows and int((out_i[:, 0] == -2).sum()) == status  # the rows it marked
        status = call(2, out_d, out_i)
    given_d, given_i = torch.empty(n_rows, width), torch.empty((n_rows, width), dtype=torch.int64)
    given = call(3, given_d, given_i)
    assert given == min(status, 0)
    if status == 0:
        assert torch.equal(given_d, out_d) and torch.equal(given_i, out_i)
    return status, out_d, out_i


@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("data", ["few values", "continuous", "inner ties", "with infinities"])
@pytest.mark.parametrize("width", [1, 4, 10, 31, 32, 40])
def test_select_ties_few_is_select_ties(tie_break, data, width):
    """FAISS flat's small tie selection (the top width + 1 by one pass, the tie rule only where
    the result depends on it) == lq_select_ties, row for row: ties inside the first width, at
    the width-th distance, none, +inf distances (overflow), rows of fewer keys than width + 1,
    widths past its sorted list (32)."""
    g = torch.Generator().manual_seed(width * 7 + len(data))
    for n_keys in (1, width, width + 1, 45, 600):
        n_rows = 9
        if data == "few values":
            distances = torch.randint(0, 4, (n_rows, n_keys), generator=g).float()
        elif data == "continuous":
            distances = torch.rand(n_rows, n_keys, generator=g) * 10
        elif data == "inner ties":  # equal pairs among the nearest, none at the width-th
            distances = torch.rand(n_rows, n_keys, generator=g) + 1
            distances[:, ::5] = 0.5
            distances[:, 1::7] = 0.25
        else:
            distances = torch.randint(0, 50, (n_rows, n_keys), generator=g).float()
            distances[torch.rand(n_rows, n_keys, generator=g) < 0.3] = float("inf")
            distances[:, 0] = torch.rand(n_rows, generator=g)  # a finite first distance
        rows = torch.randint(0, 1000, (n_rows,), generator=g)
        seeds = tuple(int(x) for x in torch.randint(0, 2**32, (2,), generator=g))
        reference = kernel_ties.select_ties(distances.contiguous(), width, tie_break, seeds, rows)
        status, out_d, out_i = _select_ties_few(distances.contiguous(), width, tie_break, seeds, rows)
        assert status == 0 and torch.equal(out_d, reference[0]) and torch.equal(out_i, reference[1]), n_keys


@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("width", [3, 40])
def test_select_ties_few_reports_what_is_not_finite(tie_break, width):
    """A row whose first distance is not finite (a query with a NaN or an infinity) or with a
    NaN anywhere: -2 (FAISS flat's small search then declines), before any seed is read."""
    g = torch.Generator().manual_seed(width)
    for row, column, value in [
        (0, 0, float("nan")),
        (2, 0, float("inf")),
        (1, 0, float("-inf")),
        (2, 37, float("nan")),
        (1, 59, float("nan")),
        (0, 16, float("nan")),
    ]:
        distances = torch.rand(3, 60, generator=g)
        distances[:, 16:] += 10  # past the first 16, blocks the vector compare skips whole
        distances[row, column] = value
        assert _select_ties_few(distances, width, tie_break, (1, 2), torch.arange(3))[0] == -2, (row, column)


def _general(matcher):
    """The matcher with its compiled tie selection declined (the general path: the raw search
    and the torch tie rule), same state."""
    import copy

    general = copy.copy(matcher)
    general._kernel_keys = lambda: None
    general._dense = lambda: False
    return general


def _compiled(matcher) -> bool:
    """Whether ``search`` takes a compiled tie selection: one compiled call over the packed keys
    (the kernel's scan), or the backend's distances and the compiled selection."""
    return matcher._kernel_keys() is not None or matcher._dense()


SMALL_MATCHERS = {
    "kernel": lambda **kw: make_matcher("kernel", **kw),
    "auto": lambda **kw: make_matcher("auto", **kw),
    "faiss_flat": lambda **kw: make_matcher("faiss_flat", **kw),
    "faiss_flat_1_thread": lambda **kw: make_matcher("faiss_flat", n_threads=1, **kw),
    "cdist": lambda **kw: make_matcher("cdist", **kw),
}
"""Every exact CPU matcher whose searches select ties in the compiled kernel."""


def _keys(data: str, g: torch.Generator) -> torch.Tensor:
    if data == "tied":
        keys = torch.randint(0, 3, (500, 16), generator=g).float() * 0.5
        keys[:150] = 0.0
        return keys
    return torch.rand(500, 16, generator=g)


@pytest.mark.parametrize("name", sorted(SMALL_MATCHERS))
@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("data", ["continuous", "tied"])
def test_small_searches_equal_the_general_path(name, tie_break, data):
    """The compiled tie selection (kernel, auto: one compiled call of the scan and every tie;
    FAISS flat, cdist: their own distances and the C tie selection) gives the general path's
    results and leaves the generator in the same state, call after call."""
    g = torch.Generator().manual_seed(3)
    keys = _keys(data, g)
    make = SMALL_MATCHERS[name]
    small, general = make(tie_break=tie_break, seed=5), make(tie_break=tie_break, seed=5)
    small.add(keys)
    general.add(keys)
    general = _general(general)
    taken = 0
    for step in range(12):
        batch = [1, 3, 10][step % 3]
        queries = (
            torch.randint(0, 3, (batch, 16), generator=g).float() * 0.5
            if data == "tied"
            else torch.rand(batch, 16, generator=g)
        )
        if data == "tied" and step % 2:
            queries[0] = 0.0  # the "nothing sensed" query: hundreds of entries tied
        k = [1, 4, 10, 15, 40][step % 5]  # 40: past the sorted lists
        taken += _compiled(small)
        a = small.search(queries, k)
        b = general.search(queries, k)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]), (name, step)
        assert torch.equal(small.generator.get_state(), general.generator.get_state())
    assert taken > 0  # the compiled path did run


@pytest.mark.parametrize("name", sorted(SMALL_MATCHERS))
@pytest.mark.parametrize("data", ["continuous", "tied"])
def test_small_searches_of_some_rows_equal_the_whole_call(name, data):
    """With a call's seeds and row numbers (how a consumer searches a few rows of a call), the
    compiled path gives those rows of the whole call and draws nothing."""
    g = torch.Generator().manual_seed(4)
    keys = _keys(data, g)
    matcher = SMALL_MATCHERS[name](seed=1)
    matcher.add(keys)
    queries = (
        torch.rand(12, 16, generator=g) if data == "continuous" else keys[torch.randint(0, 500, (12,), generator=g)]
    )
    state = matcher.generator.get_state()
    whole = _general(matcher).search(queries, 6, generator=torch.Generator().manual_seed(9))
    seeds = draw_tie_seeds(torch.Generator().manual_seed(9))
    rows = torch.tensor([11, 0, 7])
    assert _compiled(matcher)
    part = matcher.search(queries[rows], 6, seeds=seeds, rows=rows)
    assert torch.equal(part[0], whole[0][rows]) and torch.equal(part[1], whole[1][rows])
    assert torch.equal(matcher.generator.get_state(), state)


@pytest.mark.parametrize("name", sorted(SMALL_MATCHERS))
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_small_searches_of_overflowing_distances_equal_the_general_path(name, tie_break):
    """Finite keys and queries whose L1 distances overflow to +inf: at the first key or at
    others only (selected like any tie at +inf, here at the k-th distance)."""
    g = torch.Generator().manual_seed(8)
    keys = torch.rand(300, 8, generator=g)
    keys[1::3, :4] = 3e38  # keys 1, 4, 7, ...
    queries = torch.rand(6, 8, generator=g)
    queries[1:4, :2] = -3e38  # every distance overflows
    queries[4, 0] = 2e38  # only the distances to keys 1, 4, 7, ... overflow
    small, general = (
        SMALL_MATCHERS[name](tie_break=tie_break, seed=2),
        SMALL_MATCHERS[name](tie_break=tie_break, seed=2),
    )
    small.add(keys)
    general.add(keys)
    general = _general(general)
    for batch, k in [
        (slice(0, 6), 5),
        (slice(1, 2), 3),
        (slice(0, 1), 7),
        (slice(1, 4), 120),
        (slice(4, 5), 20),
        (slice(4, 5), 250),
    ]:
        a = small.search(queries[batch].contiguous(), k)
        b = general.search(queries[batch].contiguous(), k)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]), (batch, k)
        assert torch.equal(small.generator.get_state(), general.generator.get_state())
    assert bool(torch.isinf(a[0]).any()) == (k == 250)


@pytest.mark.parametrize("name", sorted(SMALL_MATCHERS))
def test_small_searches_refuse_bad_queries_like_the_general_path(name):
    matcher = SMALL_MATCHERS[name]()
    matcher.add(torch.rand(50, 4))
    state = matcher.generator.get_state()
    with pytest.raises(ValueError, match="NaN or infinite"):
        matcher.search(torch.tensor([[0.0, float("nan"), 0.0, 0.0]]), 3)
    with pytest.raises(ValueError, match="NaN or infinite"):
        matcher.search(torch.tensor([[0.0, 0.0, 0.0, 0.0]] * 2 + [[0.0, 0.0, float("-inf"), 0.0]]), 3)
    with pytest.raises(ValueError, match="NaN or infinite"):  # seeds and rows given: the same check
        matcher.search(torch.tensor([[float("inf"), 0.0, 0.0, 0.0]]), 3, seeds=(1, 2), rows=torch.tensor([4]))
    assert torch.equal(matcher.generator.get_state(), state)  # a refused call draws nothing
    with pytest.raises(ValueError, match="shape"):
        matcher.search(torch.zeros(1, 5), 3)
    with pytest.raises(ValueError, match="shape"):
        matcher.search(torch.zeros(4), 3)
    with pytest.raises(ValueError, match="rows must be"):
        matcher.search(torch.zeros(2, 4), 3, seeds=(1, 2), rows=torch.arange(3))
    for k in (0, -1, True, 2.0):
        with pytest.raises(ValueError, match="k must be"):
            matcher.search(torch.zeros(1, 4), k)
    # k > N pads, as the general path does
    distances, indices = matcher.search(torch.zeros(1, 4), 53)
    assert bool(torch.isinf(distances[:, 50:]).all()) and bool((indices[:, 50:] == -1).all())
    assert sorted(indices[0, :50].tolist()) == list(range(50))


@pytest.mark.parametrize("name", sorted(SMALL_MATCHERS))
def test_queries_are_validated_before_any_path(name):
    """Queries of another dtype or layout, numpy queries and float row numbers are converted by
    the validation every search starts with: the same results as the plain call, whatever path
    then searches."""
    g = torch.Generator().manual_seed(2)
    keys, queries = torch.rand(50, 4, generator=g), torch.rand(3, 4, generator=g)
    expected = None
    for variant in (queries, queries.double(), queries.t().contiguous().t(), queries.numpy()):
        matcher = SMALL_MATCHERS[name](seed=7)
        matcher.add(keys)
        found = matcher.search(variant, 3)
        expected = found if expected is None else expected
        assert torch.equal(found[0], expected[0]) and torch.equal(found[1], expected[1])
    float_rows = matcher.search(queries, 3, seeds=(1, 2), rows=torch.arange(3).float())
    assert torch.equal(float_rows[1], matcher.search(queries, 3, seeds=(1, 2), rows=torch.arange(3))[1])


# --- the cdist matcher (torch's distances) ------------------------------------------------------


@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("data", ["continuous", "tied"])
def test_cdist_dense_path_equals_its_torch_search(tie_break, data):
    """On CPU the cdist matcher selects from torch.cdist's whole rows by the C tie rule (the
    dense path, in blocks); that is what its torch search (top-k blocks, re-searches of tied
    rows) gives, bit for bit, generator state included."""
    g = torch.Generator().manual_seed(6)
    keys = _keys(data, g)
    for max_block_bytes in (256 * 2**20, 4 * 500 * 7):  # one block; blocks of 7 rows
        matcher = CdistMatcher(tie_break=tie_break, seed=2, max_block_bytes=max_block_bytes)
        matcher.add(keys)
        assert matcher._dense()
        queries = torch.cat([keys[:40], torch.rand(40, 16, generator=g), torch.zeros(3, 16)])
        for k in (1, 5, 30):
            reference_generator = torch.Generator().manual_seed(11)
            reference = search_with_ties(
                matcher._search_raw, queries, k, 500, tie_break=tie_break, generator=reference_generator
            )
            generator = torch.Generator().manual_seed(11)
            found = _general(matcher).search(queries, k, generator=generator)
            assert torch.equal(found[0], reference[0]) and torch.equal(found[1], reference[1]), (max_block_bytes, k)
            assert torch.equal(generator.get_state(), reference_generator.get_state())
        assert data == "continuous" or (found[0][:, 1:] == found[0][:, :-1]).any()


def test_cdist_keeps_its_torch_search_for_p_other_than_1_and_tiny_blocks():
    """p != 1 searches by torch.cdist + topk (no kernel at all); blocks smaller than one query
    row against every key keep the torch blocks too."""
    keys = torch.randint(0, 3, (60, 4)).float()
    for matcher in (CdistMatcher(p=2.0), CdistMatcher(p=0.5), CdistMatcher(max_block_bytes=200)):
        matcher.add(keys)
        assert not matcher._dense() and matcher._kernel_keys() is None
        generator = torch.Generator().manual_seed(1)
        reference = search_with_ties(
            matcher._search_raw, keys[:5], 4, 60, tie_break="random", generator=torch.Generator().manual_seed(1)
        )
        found = matcher.search(keys[:5], 4, generator=generator)
        assert torch.equal(found[0], reference[0]) and torch.equal(found[1], reference[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cdist_on_cuda_keeps_its_torch_search():
    keys = torch.randint(0, 3, (300, 8)).float()
    matcher = CdistMatcher(device="cuda")
    matcher.add(keys)
    assert not matcher._dense() and matcher._kernel_keys() is None
    distances, indices = matcher.search(keys[:2].cuda(), 3)
    assert distances.device.type == "cuda" and bool((distances == 0).all())


def test_cdist_sums_as_kernels_detects_another_order(monkeypatch):
    """torch.cdist sums each pair as the kernels do (the compiled lazy-Q engine then decides as
    the cdist matcher's searches); a torch summing otherwise is detected. The cdist matcher
    itself never scans with the kernel: torch computes its distances."""
    dims = (1, 3, 5, 16, 32, 34)
    monkeypatch.setattr(cdist_module, "_SUMS_AS_KERNELS", {})
    assert all(cdist_module.cdist_sums_as_kernels(dim) for dim in dims)  # this torch: one loop per pair
    original = torch.cdist

    def pairwise_sums(queries, keys, p=2.0, compute_mode=None):  # torch.sum's order, not a loop
        return (queries[:, None, :] - keys[None, :, :]).abs().sum(-1) if p == 1.0 else original(queries, keys, p=p)

    monkeypatch.setattr(cdist_module, "_SUMS_AS_KERNELS", {})
    monkeypatch.setattr(torch, "cdist", pairwise_sums)
    assert not any(cdist_module.cdist_sums_as_kernels(dim) for dim in (5, 16, 32, 34))  # (D <= 4: the same order)
    matcher = CdistMatcher()
    matcher.add(torch.rand(50, 16))
    assert matcher._kernel_keys() is None and matcher._dense()


@pytest.mark.skipif(not kernels.available(), reason="no compiled kernels")
@pytest.mark.parametrize("name", ["kernel", "auto"])
def test_a_small_search_is_one_compiled_call_and_a_large_one_is_not(monkeypatch, name):
    """Below base.SMALL_SEARCH_WORK query-key-component terms (and k <= SMALL_SEARCH_WIDTH) a CPU
    search of the kernel's packed keys is one compiled call (kernel_ties.search_ties); at or above
    it, or wider, the general path searches."""
    from lazyq_torch.matchers import base

    calls = []
    original = kernel_ties.search_ties
    monkeypatch.setattr(kernel_ties, "search_ties", lambda *a, **kw: calls.append(a[0].shape) or original(*a, **kw))
    dim, n_keys = 8, 1024
    matcher = make_matcher(name, seed=0)
    matcher.add(torch.rand(n_keys, dim, generator=torch.Generator().manual_seed(0)))
    largest = (base.SMALL_SEARCH_WORK - 1) // (n_keys * dim)
    matcher.search(torch.rand(1, dim), 10)
    matcher.search(torch.rand(largest, dim), kernel_ties.SMALL_SEARCH_WIDTH)
    assert calls == [(1, dim), (largest, dim)]
    matcher.search(torch.rand(largest + 1, dim), 10)
    matcher.search(torch.rand(1, dim), kernel_ties.SMALL_SEARCH_WIDTH + 1)
    assert len(calls) == 2
