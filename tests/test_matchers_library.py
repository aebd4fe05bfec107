"""The matchers as a library: len, remove / replace (a capacity-bounded memory), state_dict /
load_state_dict, metric="l1" | "l2", the subclass hooks, device checks at construction."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from lazyq_torch.matchers import (
    MATCHERS,
    AutoMatcher,
    CdistMatcher,
    FaissFlatMatcher,
    FaissIVFMatcher,
    KernelIVFMatcher,
    KernelMatcher,
    Matcher,
    MatcherCapabilities,
    kernels,
    load_matcher,
    make_matcher,
)
from lazyq_torch.testing import check_matcher, check_search_result

MUTABLE = {
    "cdist": lambda **kw: CdistMatcher(n_threads=1, **kw),
    "cdist_l2": lambda **kw: CdistMatcher(metric="l2", n_threads=1, **kw),
    "kernel": lambda **kw: KernelMatcher(n_threads=1, **kw),
    "faiss_flat": lambda **kw: FaissFlatMatcher(n_threads=1, **kw),
    "faiss_flat_l2": lambda **kw: FaissFlatMatcher(metric="l2", n_threads=1, **kw),
    "auto": lambda **kw: AutoMatcher(n_threads=1, **kw),
    "auto_l2": lambda **kw: AutoMatcher(metric="l2", n_threads=1, **kw),
}
IVF = {
    "faiss_ivf": lambda **kw: FaissIVFMatcher(nlist=4, nprobe=2, min_points_per_list=5, n_threads=1, **kw),
    "kernel_ivf": lambda **kw: KernelIVFMatcher(nlist=4, nprobe=2, min_points_per_list=5, n_threads=1, **kw),
}


def _tied(n_keys: int, dim: int, n_queries: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys from 6 distinct rows (many exact ties, a zero row) and queries among them and beyond."""
    generator = torch.Generator().manual_seed(seed)
    distinct = torch.cat([torch.zeros(1, dim), torch.rand((5, dim), generator=generator).round(decimals=1)])
    keys = distinct[torch.randint(0, 6, (n_keys,), generator=generator)]
    queries = torch.cat([distinct, torch.rand((n_queries - 6, dim), generator=generator)])
    return keys, queries


def _searches(matcher: Matcher, queries: torch.Tensor, widths=(1, 5, 40)) -> list:
    return [matcher.search(queries, k, generator=torch.Generator().manual_seed(k)) for k in widths]


def _assert_same(first: list, second: list) -> None:
    for (d1, i1), (d2, i2) in zip(first, second, strict=True):
        assert torch.equal(d1, d2) and torch.equal(i1, i2), (d1, i1, d2, i2)


# --- remove / replace ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(MUTABLE))
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_replace_and_remove_equal_a_rebuild(name, tie_break):
    make = MUTABLE[name]
    keys, queries = _tied(120, 8, 20)
    matcher = make(tie_break=tie_break)
    matcher.add(keys[:70])
    matcher.add(keys[70:])
    _searches(matcher, queries)  # caches (packed keys, FAISS's views) made before the writes
    ids = torch.tensor([119, 0, 64, 3, 17])
    new = torch.rand((5, 8), generator=torch.Generator().manual_seed(9))
    matcher.replace(ids, new)
    expected = keys.clone()
    expected[ids] = new
    rebuilt = make(tie_break=tie_break)
    rebuilt.add(expected)
    _assert_same(_searches(matcher, queries), _searches(rebuilt, queries))
    matcher.remove(np.array([5, 119, 64]))
    expected = torch.from_numpy(np.delete(expected.numpy(), [5, 119, 64], axis=0))
    rebuilt = make(tie_break=tie_break)
    rebuilt.add(expected)
    assert len(matcher) == matcher.ntotal == 117 and matcher.dim == 8
    _assert_same(_searches(matcher, queries), _searches(rebuilt, queries))


def test_len_is_ntotal():
    matcher = make_matcher("cdist")
    assert len(matcher) == 0
    matcher.add(torch.zeros(4, 3))
    matcher.add(torch.ones(2, 3))
    assert len(matcher) == 6
    matcher.remove([1, 2])
    assert len(matcher) == 4


def test_replace_never_writes_the_callers_keys():
    keys = torch.rand(10, 4)
    copy = keys.clone()
    matcher = CdistMatcher(tie_break="index")
    matcher.add(keys)  # CPU float32 contiguous: the matcher keeps this very tensor
    matcher.replace([2], torch.full((1, 4), 9.0))
    assert torch.equal(keys, copy)
    assert matcher.search(torch.full((1, 4), 9.0), 1)[1].tolist() == [[2]]


@pytest.mark.skipif(not kernels.available(), reason="compiled kernels not built")
def test_kernel_replace_keeps_sparse_block_columns_right():
    # Sparse keys: the kernel's large scans skip the block columns that are zero in every key of
    # a block. A replaced key with a component where its block had none must be scanned there.
    keys = torch.zeros(4096, 16)
    keys[:, 0] = torch.arange(4096, dtype=torch.float32) / 4096
    matcher = KernelMatcher(n_threads=1, tie_break="index")
    matcher.add(keys)
    # 80 queries x 4096 keys x 16 components: above the small-call size, so the packed scan with
    # the block columns runs; it skips a component zero in every key of a block and in the query
    # (7 and 12 in these queries, where the new keys are not zero)
    queries = torch.rand((80, 16), generator=torch.Generator().manual_seed(2)) * (torch.arange(16) % 5 == 4)
    matcher.search(queries, 3)
    assert matcher._columns is not None  # the sparse scan is in use
    new = torch.zeros(2, 16)
    new[:, 7] = 5.0
    new[1, 12] = 0.25
    matcher.replace([40, 2000], new)
    expected = keys.clone()
    expected[[40, 2000]] = new
    rebuilt = KernelMatcher(n_threads=1, tie_break="index")
    rebuilt.add(expected)
    queries[:2] = new
    _assert_same(_searches(matcher, queries, (1, 3, 10)), _searches(rebuilt, queries, (1, 3, 10)))


@pytest.mark.skipif(not kernels.available(), reason="compiled kernels not built")
def test_kernel_replace_is_not_hidden_by_the_wide_search_memo():
    # Widths above N / 4 sort dense rows and remember them per packed keys: after replace the
    # same queries must see the new keys.
    keys, queries = _tied(64, 6, 10)
    matcher = KernelMatcher(n_threads=1, tie_break="index")
    matcher.add(keys)
    matcher.search(queries, 40)
    matcher.replace([0, 1], queries[:2] + 0.0)
    rebuilt = KernelMatcher(n_threads=1, tie_break="index")
    expected = keys.clone()
    expected[:2] = queries[:2]
    rebuilt.add(expected)
    _assert_same(_searches(matcher, queries, (40,)), _searches(rebuilt, queries, (40,)))


@pytest.mark.parametrize("name", sorted(IVF))
def test_ivf_refuses_remove_and_replace_naming_itself(name):
    matcher = IVF[name]()
    matcher.add(torch.rand(30, 4))
    assert matcher.capabilities.mutable is False
    for call in (
        lambda: matcher.remove([0]),
        lambda: matcher.replace([0], torch.zeros(1, 4)),
        lambda: matcher.remove([999]),
    ):  # refused before the ids are even looked at
        with pytest.raises(NotImplementedError, match=type(matcher).__name__ + " cannot .* inverted lists"):
            call()
    assert matcher.ntotal == 30


@pytest.mark.parametrize(
    "ids, message",
    [
        ([10], r"ids must be in \[0, ntotal=10\), got 10"),
        ([-1], r"ids must be in \[0, ntotal=10\), got -1"),
        ([3, 3], "ids must be distinct"),
        ([[1, 2]], "ids must be a 1-D array"),
        (torch.tensor([1.5]), "ids must be integers"),
        (True, "ids must be integers"),
        ("a", "ids must be"),
    ],
)
def test_bad_ids_are_refused_with_the_reason(ids, message):
    matcher = CdistMatcher()
    matcher.add(torch.rand(10, 3))
    with pytest.raises(ValueError, match=message):
        matcher.remove(ids)
    assert matcher.ntotal == 10


def test_replace_checks_its_keys():
    matcher = FaissFlatMatcher()
    matcher.add(torch.rand(10, 3))
    with pytest.raises(ValueError, match=r"keys must have one row per id, shape \(2, 3\), got shape \(1, 3\)"):
        matcher.replace([1, 2], torch.zeros(1, 3))
    with pytest.raises(ValueError, match="NaN or infinite"):
        matcher.replace([1], torch.tensor([[0.0, float("nan"), 0.0]]))
    matcher.replace([], torch.zeros(0, 3))  # nothing to do
    assert matcher.ntotal == 10


def test_remove_compacts_as_numpy_delete():
    matcher = FaissFlatMatcher(tie_break="index")
    keys = torch.arange(6, dtype=torch.float32)[:, None] * torch.ones(1, 2)
    matcher.add(keys)
    matcher.remove([1, 4])
    distances, indices = matcher.search(torch.tensor([[5.0, 5.0]]), 4)
    assert indices.tolist() == [[3, 2, 1, 0]]  # keys 5, 3, 2, 0 in their new rows 3, 2, 1, 0
    assert distances.tolist() == [[0.0, 4.0, 6.0, 10.0]]


# --- state -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(MUTABLE) + sorted(IVF))
def test_state_round_trip_through_a_file(name, tmp_path):
    make = {**MUTABLE, **IVF}[name]
    keys, queries = _tied(200, 6, 12)
    matcher = make(seed=5)
    for part in keys.split([30, 170]):
        matcher.add(part)
    matcher.search(queries, 3)  # moves the generator and trains the IVFs
    path = tmp_path / "matcher.pt"
    torch.save(matcher.state_dict(), path)
    state = torch.load(path, weights_only=True)
    twin = load_matcher(state, n_threads=1)
    assert type(twin) is type(matcher) and twin.ntotal == 200 and twin.dim == 6
    if name in IVF:
        assert twin.effective_nlist == matcher.effective_nlist
    _assert_same([matcher.search(queries, k) for k in (1, 4, 30)], [twin.search(queries, k) for k in (1, 4, 30)])


def test_state_of_a_trained_kernel_ivf_keeps_its_lists():
    generator = torch.Generator().manual_seed(1)
    keys = torch.rand((400, 5), generator=generator)
    matcher = KernelIVFMatcher(nlist=8, nprobe=2, min_points_per_list=10, n_threads=1)
    matcher.add(keys[:80])  # trains on these 80 keys only
    matcher.add(keys[80:])
    twin = KernelIVFMatcher(nlist=8, nprobe=2, min_points_per_list=10, n_threads=1)
    twin.load_state_dict(matcher.state_dict())
    assert torch.equal(twin.centroids, matcher.centroids) and torch.equal(twin.lists, matcher.lists)
    rebuilt = KernelIVFMatcher(nlist=8, nprobe=2, min_points_per_list=10, n_threads=1)
    rebuilt.add(keys)  # trained on all 400: other lists (so the centroids must travel)
    assert not torch.equal(rebuilt.centroids, matcher.centroids)


def _state():
    matcher = CdistMatcher(seed=3)
    matcher.add(torch.rand(8, 3))
    return matcher.state_dict()


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: {"weight": torch.zeros(2)}, "state is not a matcher state: format None"),
        (lambda s: {**s, "version": 2}, "state has version 2; this lazyq_torch reads version 1"),
        (lambda s: {**s, "class": "FaissFlatMatcher"}, "state is a 'FaissFlatMatcher' state, not a 'CdistMatcher' one"),
        (lambda s: {**s, "config": {**s["config"], "p": 2.0}}, "state config p=2.0 differs from this matcher's p=1.0"),
        (lambda s: {**s, "config": {"p": 1.0}}, "state config must have the entries"),
        (lambda s: {**s, "ntotal": 9}, r"state keys must be a float32 tensor of shape \(ntotal, dim\) = \(9, 3\)"),
        (lambda s: {**s, "keys": s["keys"].double()}, "state keys must be a float32 tensor"),
        (lambda s: {**s, "keys": s["keys"] * float("inf")}, "state keys contain NaN or infinite values"),
        (lambda s: {**s, "dim": 0}, "state dim must be None or an integer >= 1"),
        (lambda s: {**s, "ntotal": -1}, "state ntotal must be an integer >= 0"),
        (
            lambda s: {**s, "generator": torch.zeros(5, dtype=torch.uint8)},
            "state generator is not a torch CPU generator",
        ),
        (lambda s: {**s, "extra": {"centroids": torch.zeros(1, 3)}}, "state extra must be empty for a CdistMatcher"),
        (lambda s: {k: v for k, v in s.items() if k != "generator"}, r"missing entries \['generator'\]"),
        (lambda s: {**s, "code": "import os"}, r"unexpected entries \['code'\]"),
        (lambda s: [s], "state must be a dict"),
    ],
)
def test_a_wrong_state_is_refused_with_the_reason_and_changes_nothing(change, message):
    matcher = CdistMatcher(seed=3, tie_break="random")
    keys = torch.rand(5, 3)
    matcher.add(keys)
    generator_state = matcher.generator.get_state()
    with pytest.raises(ValueError, match=message):
        matcher.load_state_dict(change(_state()))
    assert matcher.ntotal == 5 and torch.equal(matcher.keys, keys)
    assert torch.equal(matcher.generator.get_state(), generator_state)


def test_ivf_state_with_bad_centroids_is_refused():
    matcher = KernelIVFMatcher(nlist=2, nprobe=1, min_points_per_list=4)
    matcher.add(torch.rand(20, 3))
    state = matcher.state_dict()
    for centroids, message in (
        (torch.zeros(3, 3), r"1 <= m <= nlist=2"),
        (torch.zeros(2, 4), r"shape \(m, 3\)"),
        (torch.full((2, 3), float("nan")), "NaN"),
    ):
        with pytest.raises(ValueError, match=message):
            KernelIVFMatcher(nlist=2, nprobe=1, min_points_per_list=4).load_state_dict(
                {**state, "extra": {"centroids": centroids}}
            )


def test_load_matcher_refuses_foreign_states():
    with pytest.raises(ValueError, match="state is not a matcher state"):
        load_matcher({"keys": torch.zeros(1, 1)})
    with pytest.raises(ValueError, match="'MyMatcher' state; load_matcher builds"):
        load_matcher({**_state(), "class": "MyMatcher"})


def test_state_holds_no_python_objects():
    state = _state()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)  # raises on anything but tensors and plain values
    assert loaded["format"] == "lazyq_torch.matcher" and loaded["config"] == {
        "tie_break": "random",
        "seed": 3,
        "p": 1.0,
    }


# --- metric --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cdist_l2", "faiss_flat_l2", "auto_l2"])
def test_l2_matchers_pass_the_contract_and_say_l2(name):
    make = MUTABLE[name]
    assert make().capabilities.metric == "l2"
    check_matcher(make)


def test_l2_matchers_agree_with_each_other_and_brute_force():
    keys, queries = _tied(150, 7, 15)
    results = {}
    for name in ("cdist_l2", "faiss_flat_l2", "auto_l2"):
        matcher = MUTABLE[name](tie_break="index")
        matcher.add(keys)
        results[name] = matcher.search(queries, 12)
        check_search_result(name, keys, queries, 12, *results[name], p=2.0)
    for name in ("faiss_flat_l2", "auto_l2"):
        torch.testing.assert_close(results[name][0], results["cdist_l2"][0], rtol=1e-6, atol=1e-6)


def test_auto_l2_chooses_faiss_on_cpu_and_never_delegates():
    from lazyq_torch.lazy.backends import delegates

    matcher = AutoMatcher(metric="l2")
    assert matcher.capabilities.engine == "faiss" and not matcher.capabilities.delegate
    matcher.add(torch.rand(5, 3))
    assert isinstance(matcher.backend, FaissFlatMatcher) and matcher.backend.metric == "l2"
    assert matcher.capabilities.metric == "l2" and not delegates(matcher)
    assert not delegates(CdistMatcher(metric="l2")) and delegates(CdistMatcher(metric="l1"))


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: CdistMatcher(metric="cosine"), r"metric must be one of \['l1', 'l2'\], got 'cosine'"),
        (lambda: FaissFlatMatcher(metric="L2"), r"metric must be one of \['l1', 'l2'\], got 'L2'"),
        (lambda: AutoMatcher(metric=2), r"metric must be one of"),
        (lambda: KernelMatcher(metric="l2"), r"metric must be 'l1' for the compiled L1 kernel, got 'l2'"),
        (lambda: CdistMatcher(3.0, metric="l2"), r"metric='l2' means p=2, got p=3.0 too"),
    ],
)
def test_bad_metric_is_refused(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_cdist_metric_is_p():
    assert CdistMatcher(metric="l2").p == 2.0 and CdistMatcher(2.0).metric == "l2"
    assert CdistMatcher(metric="l1").capabilities.metric == "l1"


# --- devices ---------------------------------------------------------------------------------------------


@pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has CUDA")
@pytest.mark.parametrize("name", ["cdist", "auto"])
def test_a_device_this_torch_cannot_use_is_refused_at_construction(name):
    why = "this torch has no CUDA" if torch.version.cuda is None else "no CUDA device is available"
    with pytest.raises(ValueError, match=rf"^device must be 'cpu' on this machine, got 'cuda' \({why}\)$"):
        make_matcher(name, device="cuda")


@pytest.mark.parametrize("name", ["cdist", "auto"])
def test_a_device_that_is_no_device_is_refused(name):
    with pytest.raises(ValueError, match=r"^device must be a torch device such as 'cpu'"):
        make_matcher(name, device="gpu0")


# --- the subclass contract -------------------------------------------------------------------------------


class _BruteForce(Matcher):
    """A user's matcher written against the public hooks only."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self._keys = torch.zeros(0, 0)

    @property
    def capabilities(self) -> MatcherCapabilities:
        return MatcherCapabilities(exact=True, mutable=True)

    def add_keys(self, keys):
        self._keys = torch.cat([self._keys.reshape(0, keys.shape[1]) if not len(self._keys) else self._keys, keys])

    def raw_search(self, queries, k):
        distances = (queries[:, None, :] - self._keys[None, :, :]).abs().sum(-1)
        values, order = distances.sort(dim=1, stable=True)
        return values[:, :k].contiguous(), order[:, :k].contiguous()

    def clear_keys(self):
        self._keys = torch.zeros(0, 0)

    def remove_keys(self, ids):
        keep = torch.ones(len(self._keys), dtype=torch.bool)
        keep[ids] = False
        self._keys = self._keys[keep]

    def replace_keys(self, ids, keys):
        self._keys = self._keys.clone()
        self._keys[ids] = keys

    def stored_keys(self):
        return self._keys


class _OldStyle(Matcher):
    """A matcher written against the former private hook names."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self._inner = CdistMatcher(tie_break="index")

    def _add(self, keys):
        self._inner.add(keys)

    def _search_raw(self, queries, k):
        return self._inner._search_raw(queries, k)

    def _reset(self):
        self._inner.reset()


@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_a_matcher_on_the_public_hooks_passes_check_matcher(tie_break):
    check_matcher(lambda: _BruteForce(tie_break=tie_break))
    assert _BruteForce._search_raw is _BruteForce.raw_search and _BruteForce._add is _BruteForce.add_keys


def test_the_former_hook_names_still_work():
    matcher = _OldStyle(tie_break="index")
    assert _OldStyle.raw_search is _OldStyle._search_raw and _OldStyle.clear_keys is _OldStyle._reset
    matcher.add(torch.eye(3))
    assert matcher.search(torch.eye(3)[:1], 2)[1].tolist() == [[0, 1]]
    with pytest.raises(NotImplementedError, match="_OldStyle cannot remove keys"):
        matcher.remove([0])
    with pytest.raises(NotImplementedError, match="_OldStyle cannot save its state: it does not implement stored_keys"):
        matcher.state_dict()
    matcher.reset()
    assert matcher.ntotal == 0 and matcher._inner.ntotal == 0


class _ReplaceIntoCallersTensor(CdistMatcher):
    def replace_keys(self, ids, keys):
        self.keys[ids] = keys  # no copy: writes into the tensor given to add
        self._packed = self._small = None


class _StalePacked(KernelMatcher):
    def replace_keys(self, ids, keys):
        self._owned = self._chunks[0] = self.keys.clone()
        self._chunks[0][ids] = keys  # the packed keys of the kernel are left as they were


class _RemoveLeavesHoles(CdistMatcher):
    def remove_keys(self, ids):
        stored = self.keys.clone()
        stored[ids] = 1e6  # far away instead of deleted
        self._chunks = [stored[: stored.shape[0] - ids.numel()]]
        self._packed = self._small = None


class _LoadWithoutGenerator(CdistMatcher):
    def load_state_dict(self, state):
        super().load_state_dict(state)
        self._generator.manual_seed(self.seed)


class _StateWithPythonObjects(CdistMatcher):
    def state_dict(self):
        return {
            **super().state_dict(),
            "config": {"tie_break": self.tie_break, "seed": self.seed, "p": self.p, "device": torch.device("cpu")},
        }


@pytest.mark.parametrize(
    "broken, message",
    [
        (_ReplaceIntoCallersTensor, "replace must never write into the tensors given to add"),
        (_StalePacked, r"\[replace, k="),
        (_RemoveLeavesHoles, r"\[remove"),
        (_LoadWithoutGenerator, r"\[state k="),
        (_StateWithPythonObjects, r"\[state\] state.config.device is a device"),
    ],
)
def test_check_matcher_catches_broken_capacity_and_state(broken, message):
    if broken is _StalePacked and not kernels.available():
        pytest.skip("compiled kernels not built")
    with pytest.raises(AssertionError, match=message):
        check_matcher(lambda: broken(tie_break="random", seed=0))


def test_every_library_matcher_states_whether_it_is_mutable():
    for name in MATCHERS:
        matcher = make_matcher(name)
        assert matcher.capabilities.mutable == (name not in ("faiss_ivf", "kernel_ivf")), name


class _ReplaceOnly(_BruteForce):
    remove_keys = Matcher.remove_keys  # implements replace_keys but not remove_keys


def test_remove_and_replace_are_refused_one_by_one():
    matcher = _ReplaceOnly(tie_break="index")
    matcher.add(torch.eye(4))
    matcher.replace([1], torch.full((1, 4), 7.0))
    assert matcher.search(torch.full((1, 4), 7.0), 1)[1].tolist() == [[1]]
    with pytest.raises(NotImplementedError, match="_ReplaceOnly cannot remove keys: it does not implement"):
        matcher.remove([0])
