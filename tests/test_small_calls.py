"""The per-call path of the exact CPU searches (issue 18, item 3): the C tie flags and the
block columns computed once give exactly what the general path gives."""

from __future__ import annotations

import pytest
import torch

from lazyq_torch.matchers import kernels, make_matcher
from lazyq_torch.matchers import ties as ties_module
from lazyq_torch.matchers.ties import search_with_ties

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
    count, flags = kernels.tie_flags(d, min(k, width))
    kk = min(k, width)
    runs = ((d[:, 1:kk] == d[:, :kk - 1]) & torch.isfinite(d[:, 1:kk])).any(dim=1)
    boundary = (d[:, kk] == d[:, kk - 1]) & torch.isfinite(d[:, kk - 1]) if width > k else torch.zeros(400, dtype=torch.bool)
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
def test_the_c_flags_path_equals_the_torch_path(monkeypatch, tie_break, k):
    """search_with_ties with the C flags (CPU) == with the torch expressions (as on an accelerator)."""
    g = torch.Generator().manual_seed(k)
    keys = torch.randint(0, 3, (500, 8), generator=g).float()  # many exact ties
    queries = torch.cat([keys[:20], torch.randint(0, 3, (20, 8), generator=g).float(), torch.rand(10, 8, generator=g)])
    matcher = make_matcher("kernel", tie_break=tie_break)
    matcher.add(keys)

    def run():
        return search_with_ties(matcher._search_raw, queries, k, 500, tie_break=tie_break,
                                generator=torch.Generator().manual_seed(7))

    fast = run()
    monkeypatch.setattr(ties_module, "_tie_flags", lambda distances, k: (-1, None))  # as on an accelerator
    slow = run()
    assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])
    assert k == 1 or (fast[0][:, 1:] == fast[0][:, :-1]).any()  # the data did have ties to break


def _general(matcher):
    """The matcher with its one-call small search declined (the general path), same state."""
    import copy

    general = copy.copy(matcher)
    general._search_small = lambda *args, **kwargs: None
    if hasattr(matcher, "_backend") and matcher._backend is not None:
        general._backend = copy.copy(matcher._backend)
        general._backend._search_small = lambda *args, **kwargs: None
    return general


@pytest.mark.parametrize("name", ["kernel", "auto", "faiss_flat"])
@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize("data", ["continuous", "tied"])
def test_small_searches_equal_the_general_path(name, tie_break, data):
    """The one-call small search (kernel: every tie in C; FAISS flat: rows without ties) gives
    the general path's results and leaves the generator in the same state, call after call."""
    g = torch.Generator().manual_seed(3)
    if data == "tied":
        keys = torch.randint(0, 3, (500, 16), generator=g).float() * 0.5
        keys[:150] = 0.0
    else:
        keys = torch.rand(500, 16, generator=g)
    small, general = make_matcher(name, tie_break=tie_break, seed=5), make_matcher(name, tie_break=tie_break, seed=5)
    small.add(keys)
    general.add(keys)
    general = _general(general)
    taken = 0
    for step in range(12):
        batch = [1, 3, 10][step % 3]
        queries = (torch.randint(0, 3, (batch, 16), generator=g).float() * 0.5 if data == "tied"
                   else torch.rand(batch, 16, generator=g))
        if data == "tied" and step % 2:
            queries[0] = 0.0  # the "nothing sensed" query: hundreds of entries tied
        k = [1, 4, 10, 15][step % 4]
        taken += small._search_small(queries, k, torch.Generator().manual_seed(0), None, None) is not None
        a = small.search(queries, k)
        b = general.search(queries, k)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]), (name, step)
        assert torch.equal(small.generator.get_state(), general.generator.get_state())
    assert taken > 0  # the small path did run


@pytest.mark.parametrize("name", ["kernel", "faiss_flat"])
def test_small_searches_refuse_bad_queries_like_the_general_path(name):
    matcher = make_matcher(name)
    matcher.add(torch.rand(50, 4))
    with pytest.raises(ValueError, match="NaN or infinite"):
        matcher.search(torch.tensor([[0.0, float("nan"), 0.0, 0.0]]), 3)
    with pytest.raises(ValueError, match="shape"):
        matcher.search(torch.zeros(1, 5), 3)
    with pytest.raises(ValueError, match="rows must be"):
        matcher.search(torch.zeros(2, 4), 3, seeds=(1, 2), rows=torch.arange(3))
