"""Memory coherence (paper section 4, docs/design.md §5)."""

from __future__ import annotations

import math

import pytest
import torch

from lazyq_torch.coherence import (
    CLASSES,
    PAPER_FRACTIONS,
    PAPER_FRACTIONS_ARGS,
    _nearest_others,
    coherence,
    incoherent_analytic,
    paper_pseudocode,
)
from lazyq_torch.memory import LazyMemory


def memory_from(situations: torch.Tensor, utilities, actions: torch.Tensor | None = None) -> LazyMemory:
    n = situations.shape[0]
    if actions is None:
        actions = torch.zeros(n, 2, device=situations.device)
    return LazyMemory(
        situations=situations,
        actions=actions,
        next_situations=situations,
        utilities=torch.as_tensor(utilities, device=situations.device),
    )


def random_memory(n: int = 150, d: int = 4, seed: int = 0, device="cpu") -> LazyMemory:
    """Continuous random keys: distinct distances, so the real sets have no ties."""
    generator = torch.Generator().manual_seed(seed)
    actions = torch.stack([2 * torch.rand(n, generator=generator) - 1, torch.rand(n, generator=generator)], 1)
    utilities = torch.randint(-1, 2, (n,), generator=generator)
    return memory_from(torch.rand(n, d, generator=generator).to(device), utilities.to(device), actions.to(device))


def naive_coherence(memory: LazyMemory, set_sizes, action_weight: float = 1.0) -> dict:
    """Reference: float64 L1 distances, full sort, min utility over the prefix (no ties expected)."""
    keys = memory.keys(action_weight).double().cpu()
    utilities = memory.utilities.long().cpu()
    n = len(memory)
    distances = torch.cdist(keys, keys, p=1)
    distances.fill_diagonal_(-1.0)  # the entry itself first
    order = distances.argsort(dim=1)
    table = {"k": list(set_sizes), "positive": [], "null": [], "negative": []}
    for k in set_sizes:
        classes = utilities[order[:, :k]].min(dim=1).values
        table["positive"].append(int((classes == 1).sum()) / n)
        table["null"].append(int((classes == 0).sum()) / n)
        table["negative"].append(int((classes == -1).sum()) / n)
    return table


def assert_sums_to_one(table: dict) -> None:
    assert len({len(v) for v in table.values()}) == 1
    for p, z, m in zip(table["positive"], table["null"], table["negative"]):
        assert 0.0 <= min(p, z, m) and max(p, z, m) <= 1.0
        assert p + z + m == pytest.approx(1.0, abs=1e-12)


@pytest.fixture(scope="module")
def explored_memory() -> LazyMemory:
    """A real exploration memory of 3,000 entries (small arena: p- and p+ of about 10%)."""
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.memory import explore
    from lazyq_torch.sim import CMOMMT

    return explore(CMOMMT(3, 5, 10, arena_radius=2.0, seed=1), RandomPolicy(0.05), n_steps=200)


# ---------------------------------------------------------------------------------------- analytic
def test_analytic_against_hand_computed_values():
    table = incoherent_analytic(0.5, 0.25, 0.25, [1, 2, 3])
    assert table["k"] == [1, 2, 3]
    assert table["positive"] == pytest.approx([0.5, 0.25, 0.125])
    assert table["null"] == pytest.approx([0.25, 0.75**2 - 0.25, 0.75**3 - 0.125])  # 0.25, 0.3125, 0.296875
    assert table["negative"] == pytest.approx([0.25, 0.4375, 0.578125])
    paper = incoherent_analytic(**PAPER_FRACTIONS_ARGS, set_sizes=[1, 2, 10])
    assert paper["negative"] == pytest.approx([0.212, 1 - 0.788**2, 1 - 0.788**10])
    assert paper["positive"] == pytest.approx([0.210, 0.0441, 0.210**10])
    assert_sums_to_one(paper)


def test_paper_fractions_constant():
    assert PAPER_FRACTIONS == {"positive": 0.210, "null": 0.578, "negative": 0.212}
    assert [PAPER_FRACTIONS[c] for c in CLASSES] == list(PAPER_FRACTIONS_ARGS.values())


@pytest.mark.parametrize("fractions", [(0.5, 0.25, 0.25), (0.210, 0.578, 0.212), (0.4, 0.0, 0.6)])
def test_pseudocode_describes_sets_of_two_to_the_i_minus_one(fractions):
    steps = list(range(1, 7))
    pseudo = paper_pseudocode(*fractions, set_sizes=steps)
    exact = incoherent_analytic(*fractions, set_sizes=[2 ** (i - 1) for i in steps])
    same_k = incoherent_analytic(*fractions, set_sizes=steps)
    for name in CLASSES:
        assert pseudo[name] == pytest.approx(exact[name], abs=1e-12)
        assert pseudo[name][:2] == pytest.approx(same_k[name][:2], abs=1e-12)  # k = 1, 2 agree
    differs = [max(abs(pseudo[name][i] - same_k[name][i]) for name in CLASSES) > 1e-3 for i in range(2, len(steps))]
    assert all(differs)  # k >= 3


@pytest.mark.parametrize("bad", [(0.5, 0.5, 0.5), (-0.1, 0.6, 0.5), (float("nan"), 0.5, 0.5)])
def test_analytic_rejects_invalid_fractions(bad):
    with pytest.raises(ValueError, match="fractions"):
        incoherent_analytic(*bad, set_sizes=[1])


# ---------------------------------------------------------------------------------------- measured
@pytest.mark.parametrize("incoherent", [False, True])
def test_k1_is_the_memory_fractions_exactly(explored_memory, incoherent):
    table = coherence(explored_memory, set_sizes=[1, 3], incoherent=incoherent)
    fractions = explored_memory.utility_fractions()
    assert table["k"] == [1, 3]
    assert {name: table[name][0] for name in CLASSES} == fractions
    assert_sums_to_one(table)


@pytest.mark.parametrize("matcher", ["cdist", "faiss_flat"])
def test_real_coherence_matches_naive_reference(matcher, device):
    if matcher.startswith("faiss") and device != "cpu":
        pytest.skip("FAISS matchers are CPU-only")
    memory = random_memory(n=150, device=device)
    sizes = list(range(1, 11))
    table = coherence(memory, set_sizes=sizes, matcher=matcher, action_weight=0.5, chunk_size=32)
    assert table == naive_coherence(memory, sizes, action_weight=0.5)


def test_matcher_instance_and_chunking_do_not_change_exact_results():
    from lazyq_torch.matchers import make_matcher

    memory = random_memory(n=200, seed=3)
    reference = coherence(memory, set_sizes=[1, 4, 7], chunk_size=7)
    ivf = make_matcher("faiss_ivf", nlist=4, nprobe=4, min_points_per_list=10, tie_break="random", seed=0)
    assert coherence(memory, set_sizes=[1, 4, 7], matcher=ivf) == reference
    assert coherence(memory, set_sizes=[1, 4, 7], chunk_size=1000) == reference


def test_two_clusters_are_perfectly_coherent():
    """Cluster A (all -1) at the zero vector (ties), cluster B (all 0) far away: sets never mix."""
    n_negative, n_null = 30, 70
    generator = torch.Generator().manual_seed(0)
    situations = torch.cat([torch.zeros(n_negative, 3), 10.0 + torch.rand(n_null, 3, generator=generator)])
    memory = memory_from(situations, [-1] * n_negative + [0] * n_null)
    sizes = list(range(1, 11))
    real = coherence(memory, set_sizes=sizes)
    assert real["negative"] == [0.3] * 10 and real["null"] == [0.7] * 10 and real["positive"] == [0.0] * 10
    incoherent = coherence(memory, set_sizes=sizes, incoherent=True)
    assert incoherent["negative"][0] == 0.3
    assert incoherent["negative"][-1] > 0.9  # analytic: 1 - 0.7**10 = 0.972
    assert all(b >= a for a, b in zip(incoherent["negative"], incoherent["negative"][1:]))


def test_ties_are_broken_at_random():
    """All keys equal: each set is the entry plus k - 1 others drawn without replacement.

    The 20 negative entries have the lowest indices, so index-order tie-breaking would put
    one in every set (negative fraction 1.0 at k = 10).
    """
    n, n_negative, k = 200, 20, 10
    memory = memory_from(torch.zeros(n, 4), [-1] * n_negative + [0] * (n - n_negative))
    measured = coherence(memory, set_sizes=[k], seed=5)["negative"][0]
    no_negative = math.comb(n - 1 - n_negative, k - 1) / math.comb(n - 1, k - 1)
    q = 1 - no_negative  # probability that a null entry's set holds a negative one
    expected = (n_negative + (n - n_negative) * q) / n
    standard_error = math.sqrt((n - n_negative) * q * (1 - q)) / n
    assert abs(measured - expected) <= 5 * standard_error, (measured, expected, standard_error)


def test_nearest_others_drops_self_or_last():
    class Scripted:
        def search(self, queries, k):
            indices = torch.tensor([[0, 5, 6], [7, 1, 8], [9, 2, 3], [3, 4, 5]])
            return torch.zeros(4, 3), indices

    others = _nearest_others(Scripted(), torch.zeros(4, 2), torch.tensor([0, 1, 2, 99]), kmax=3)
    assert others.tolist() == [[5, 6], [7, 8], [9, 3], [3, 4]]


def test_incoherent_agrees_with_analytic_within_sampling_error(explored_memory):
    """Measured incoherent fractions vs the exact expectation, with a computed 5-sigma bound.

    Each entry is its own set's first element (exact), its k - 1 others are independent draws
    from the N - 1 others. The expectation therefore differs from the analytic formula by
    O(k / N); both are computed here, and the standard error is that of a mean of N independent
    Bernoulli variables, at most sqrt(P (1 - P) / N).
    """
    memory = explored_memory
    n = len(memory)
    sizes = list(range(1, 11))
    fractions = memory.utility_fractions()
    n_class = {name: round(fractions[name] * n) for name in CLASSES}
    assert min(n_class.values()) > 100  # an informative memory
    measured = coherence(memory, set_sizes=sizes, incoherent=True, seed=11)
    analytic = incoherent_analytic(fractions["positive"], fractions["null"], fractions["negative"], sizes)
    n_pos, n_null = n_class["positive"], n_class["null"]
    for index, k in enumerate(sizes):
        # Expected fraction of all-positive sets and of sets without a negative.
        all_pos = n_pos / n * ((n_pos - 1) / (n - 1)) ** (k - 1)
        no_neg = (n_pos + n_null) / n * ((n_pos + n_null - 1) / (n - 1)) ** (k - 1)
        expected = {"positive": all_pos, "null": no_neg - all_pos, "negative": 1 - no_neg}
        for name in CLASSES:
            p = analytic[name][index]
            assert abs(expected[name] - p) <= k / n  # the self-exclusion bias is O(k / N)
            standard_error = math.sqrt(max(p * (1 - p), expected[name] * (1 - expected[name])) / n)
            assert abs(measured[name][index] - expected[name]) <= 5 * standard_error + 1e-12, (k, name)
    assert_sums_to_one(measured)


def test_real_memory_is_more_coherent_than_incoherent(explored_memory):
    """Paper Fig. 3: fewer negative sets than the incoherent memory at k = 10 (negative regions)."""
    sizes = [1, 10]
    real = coherence(explored_memory, set_sizes=sizes)
    incoherent = coherence(explored_memory, set_sizes=sizes, incoherent=True)
    assert_sums_to_one(real)
    assert real["negative"][1] < incoherent["negative"][1]
    assert real["null"][1] > incoherent["null"][1]


def test_seeded_and_reproducible(device):
    utilities = torch.randint(-1, 2, (60,), generator=torch.Generator().manual_seed(0))
    memory = memory_from(torch.zeros(60, 2, device=device), utilities.to(device))
    for incoherent in (False, True):
        first = coherence(memory, set_sizes=[2, 5], incoherent=incoherent, seed=3)
        assert coherence(memory, set_sizes=[2, 5], incoherent=incoherent, seed=3) == first
        assert_sums_to_one(first)


@pytest.mark.parametrize("set_sizes", [[], [0], [1, 2.5], [11]])
def test_rejects_bad_set_sizes(set_sizes):
    memory = random_memory(n=10)
    with pytest.raises(ValueError, match="set"):
        coherence(memory, set_sizes=set_sizes)
