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
