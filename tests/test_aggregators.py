"""Aggregators against naive references, masks, fully-invalid rows (docs/design.md §4, step 3)."""

from __future__ import annotations

import doctest

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import lazyq_torch.aggregators
from lazyq_torch.aggregators import REDUCTIONS, WEIGHTED_REDUCTIONS, Aggregator, inverse_distance_mean
from lazyq_torch.testing import check_aggregator, reference_inverse_distance, reference_reduction

BATCH_SHAPES = [(), (7,), (3, 5)]


def _utilities(batch: tuple[int, ...], k: int, device: str, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Values (*, k) in {-1, 0, 1} plus noise, and a mask with some fully-invalid rows."""
    generator = torch.Generator().manual_seed(seed)
    values = (
        torch.randint(-1, 2, (*batch, k), generator=generator).float()
        + torch.rand((*batch, k), generator=generator) / 4
    )
    valid = torch.rand((*batch, k), generator=generator) < 0.6
    return values.to(device), valid.to(device)


def test_reduction_names():
    assert REDUCTIONS == ("min", "mean", "max")


def test_reference_on_a_hand_example():
    values = torch.tensor([[1.0, -1.0, 0.0], [2.0, 4.0, 6.0], [5.0, 5.0, 5.0]])
    valid = torch.tensor([[True, True, True], [True, False, True], [False, False, False]])
    assert reference_reduction("min", values, valid).tolist() == [-1.0, 2.0, float("-inf")]
    assert reference_reduction("mean", values, valid).tolist() == [0.0, 4.0, float("-inf")]
    assert reference_reduction("max", values, valid).tolist() == [1.0, 6.0, float("-inf")]


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
@pytest.mark.parametrize("masked", [True, False])
def test_against_reference(device, reduction, batch, masked):
    values, valid = _utilities(batch, 5, device)
    mask = valid if masked else None
    expected = reference_reduction(reduction, values, valid if masked else torch.ones_like(valid))
    output = Aggregator(reduction)(values, mask)
    assert output.shape == batch and output.device.type == torch.device(device).type
    torch.testing.assert_close(output.cpu().double(), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_check_aggregator_passes(reduction, batch):
    check_aggregator(Aggregator(reduction), batch_shapes=[batch])


@pytest.mark.parametrize("reduction", REDUCTIONS)
def test_fully_invalid_rows_are_never_chosen(device, reduction):
    """(B, K, k) utilities of similar sets, the second candidate with only padding: its bound is
    -inf, so an argmax over the K candidates never picks it."""
    utilities = torch.tensor([[[-1.0, -1.0], [1.0, 1.0], [0.0, 1.0]]], device=device)
    valid = torch.tensor([[[True, True], [False, False], [True, True]]], device=device)
    bounds = Aggregator(reduction)(utilities, valid)
    assert bounds[0, 1] == float("-inf")
    assert int(bounds.argmax(dim=-1)) == 2


@pytest.mark.parametrize("reduction", REDUCTIONS)
def test_empty_k_axis_is_fully_invalid(reduction):
    assert torch.equal(Aggregator(reduction)(torch.zeros(3, 0)), torch.full((3,), float("-inf")))


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_k_equal_one_makes_reductions_equal(device, batch):
    values, _ = _utilities(batch, 1, device, seed=3)
    outputs = [Aggregator(reduction)(values) for reduction in REDUCTIONS]
    assert torch.equal(outputs[0], outputs[1]) and torch.equal(outputs[1], outputs[2])
    assert torch.equal(outputs[0], values[..., 0])


def test_int8_utilities_become_float(device):
    utilities = torch.tensor([[1, -1, 0], [1, 1, 1]], dtype=torch.int8, device=device)
    output = Aggregator("mean")(utilities)
    assert output.dtype == torch.get_default_dtype()
    torch.testing.assert_close(output, torch.tensor([0.0, 1.0], device=device))


def test_callable_reduction(device):
    def masked_median(values, valid):
        return values.masked_fill(~valid, torch.nan).nanmedian(dim=-1).values

    aggregator = Aggregator(masked_median)
    values = torch.tensor([[3.0, 1.0, 2.0, 9.0], [4.0, 4.0, 4.0, 4.0]], device=device)
    valid = torch.tensor([[True, True, True, False], [False, False, False, False]], device=device)
    assert aggregator(values, valid).tolist() == [2.0, float("-inf")]
    check_aggregator(aggregator)


def test_callable_with_wrong_output_shape():
    with pytest.raises(ValueError, match="must return shape"):
        Aggregator(lambda values, valid: values)(torch.zeros(2, 3))


@pytest.mark.parametrize(
    ("values_shape", "valid_shape"), [((3, 4), (3, 5)), ((3, 4), (4,)), ((2, 3, 4), (2, 3))], ids=str
)
def test_mask_shape_mismatch_names_both_shapes(values_shape, valid_shape):
    with pytest.raises(ValueError) as error:
        Aggregator("min")(torch.zeros(values_shape), torch.ones(valid_shape, dtype=torch.bool))
    assert str(values_shape) in str(error.value) and str(valid_shape) in str(error.value)


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="bool"):
        Aggregator("min")(torch.zeros(2, 3), torch.ones(2, 3))
    with pytest.raises(ValueError, match="k axis"):
        Aggregator("min")(torch.tensor(1.0))
    with pytest.raises(ValueError, match="median"):
        Aggregator("median")
    with pytest.raises(ValueError, match="callable"):
        Aggregator(3)


def test_is_a_parameterless_module():
    aggregator = Aggregator("min")
    assert isinstance(aggregator, nn.Module)
    assert not list(aggregator.parameters()) and not aggregator.state_dict()
    assert "min" in repr(aggregator)


# --- the checker itself -------------------------------------------------------------------------


class _IgnoresMask(Aggregator):
    def forward(self, values, valid=None):
        return super().forward(values, None)


class _NanForEmptyRows(Aggregator):
    def forward(self, values, valid=None):
        output = super().forward(values, valid)
        return output.masked_fill(output == float("-inf"), float("nan"))


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        (_IgnoresMask("min"), "-inf|reference"),
        (_NanForEmptyRows("mean"), "-inf"),
        (Aggregator(lambda values, valid: values[..., 0]), "ignored|order"),
        (Aggregator(lambda values, valid: values.sum(dim=-1)), "ignored"),
    ],
    ids=["ignores-mask", "nan-for-empty", "first-entry", "unmasked-sum"],
)
def test_check_aggregator_catches_violations(broken, message):
    with pytest.raises(AssertionError, match=message):
        check_aggregator(broken)


# --- properties ---------------------------------------------------------------------------------


@st.composite
def _masked_values(draw):
    batch = tuple(draw(st.lists(st.integers(1, 3), max_size=2)))
    k = draw(st.integers(1, 6))
    count = int(torch.Size(batch).numel()) * k
    values = draw(st.lists(st.floats(-100, 100, width=32), min_size=count, max_size=count))
    valid = draw(st.lists(st.booleans(), min_size=count, max_size=count))
    values = torch.tensor(values).reshape((*batch, k))
    valid = torch.tensor(valid).reshape((*batch, k))
    valid[..., draw(st.integers(0, k - 1))] = True  # at least one valid entry per row
    return values, valid


@settings(max_examples=60, deadline=None)
@given(problem=_masked_values())
def test_min_le_mean_le_max(problem):
    values, valid = problem
    low, middle, high = (Aggregator(reduction)(values, valid) for reduction in REDUCTIONS)
    # The float32 mean may round just outside [min, max]; allow one ulp-scale slack.
    slack = 1e-6 * values.abs().amax().clamp(min=1)
    assert bool((low <= middle + slack).all() and (middle <= high + slack).all() and (low <= high).all())
    assert bool(torch.isfinite(low).all())


def test_docstring_examples():
    failures, attempted = doctest.testmod(lazyq_torch.aggregators)
    assert attempted > 0 and failures == 0


# --- distance-weighted aggregation (NEC's inverse-distance kernel) ---------------------------------


def test_needs_distances_says_which_aggregators_need_them():
    assert WEIGHTED_REDUCTIONS == ("inverse_distance",)
    assert [Aggregator(name).needs_distances for name in REDUCTIONS] == [False, False, False]
    assert Aggregator("inverse_distance").needs_distances
    assert Aggregator(lambda values, valid, distances: values.sum(-1), needs_distances=True).needs_distances
    assert not Aggregator(lambda values, valid: values.sum(-1)).needs_distances


@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
@pytest.mark.parametrize("delta", [1e-3, 0.5])
def test_inverse_distance_against_reference(device, batch, delta):
    values, valid = _utilities(batch, 6, device)
    distances = torch.rand(values.shape, generator=torch.Generator().manual_seed(3)).to(device) * 2
    distances = torch.where(valid, distances, torch.full_like(distances, float("inf")))  # a search's padding
    output = Aggregator("inverse_distance", delta=delta)(values, valid, distances)
    expected = reference_inverse_distance(values, valid, distances, delta)
    assert output.device.type == torch.device(device).type
    torch.testing.assert_close(output.cpu().double(), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("delta", [1e-3, 2.0])
@pytest.mark.parametrize("batch", BATCH_SHAPES, ids=str)
def test_check_aggregator_passes_for_inverse_distance(delta, batch):
    check_aggregator(Aggregator("inverse_distance", delta=delta), batch_shapes=[batch])


def test_inverse_distance_weights_by_nearness():
    values = torch.tensor([[10.0, 0.0]])
    near_first = Aggregator("inverse_distance", delta=1e-3)(values, None, torch.tensor([[0.0, 1.0]]))
    assert near_first.item() == pytest.approx(10.0 * 1000 / (1000 + 1 / 1.001))
    # Equal distances: the plain mean.
    assert Aggregator("inverse_distance")(values, None, torch.tensor([[0.3, 0.3]])).item() == pytest.approx(5.0)


def test_inverse_distance_on_a_matchers_search():
    from lazyq_torch.matchers import CdistMatcher

    matcher = CdistMatcher(tie_break="index")
    matcher.add(torch.tensor([[0.0], [1.0], [3.0]]))
    returns = torch.tensor([1.0, 2.0, 4.0])
    distances, indices = matcher.search(torch.tensor([[0.0]]), k=5)  # two padded entries
    valid = indices >= 0
    bound = Aggregator("inverse_distance", delta=1.0)(returns[indices.clamp(min=0)], valid, distances)
    weights = torch.tensor([1.0, 0.5, 0.25])
    assert bound.item() == pytest.approx(float((weights * returns).sum() / weights.sum()))


@pytest.mark.parametrize(
    "distances, message",
    [
        (None, "distances are needed by the 'inverse_distance' aggregator"),
        (torch.ones(2, 2), r"distances must have the shape of values, \(\*, k\) = \(2, 3\), got shape \(2, 2\)"),
        (-torch.ones(2, 3), "distances must be finite and >= 0 wherever valid is True"),
        (torch.full((2, 3), float("nan")), "distances must be finite and >= 0"),
    ],
)
def test_inverse_distance_refuses_missing_or_bad_distances(distances, message):
    with pytest.raises(ValueError, match=message):
        Aggregator("inverse_distance")(torch.zeros(2, 3), None, distances)


def test_unweighted_aggregators_accept_and_ignore_distances():
    values, valid = _utilities((4,), 3, "cpu")
    for name in REDUCTIONS:
        aggregator = Aggregator(name)
        assert torch.equal(aggregator(values, valid, torch.rand(4, 3)), aggregator(values, valid))
    with pytest.raises(ValueError, match="distances must have the shape of values"):
        Aggregator("min")(values, valid, torch.rand(4, 2))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(delta=0.0), "delta must be a finite number > 0, got 0.0"),
        (dict(delta=float("inf")), "delta must be a finite number > 0"),
        (dict(delta=True), "delta must be a finite number > 0"),
        (dict(needs_distances=False), "needs_distances must be None or True for the 'inverse_distance' reduction"),
    ],
)
def test_inverse_distance_arguments_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Aggregator("inverse_distance", **kwargs)


def test_a_callable_that_needs_distances_gets_them():
    nearest = Aggregator(
        lambda values, valid, distances: values.gather(
            -1, distances.masked_fill(~valid, float("inf")).argmin(-1, keepdim=True)
        ).squeeze(-1),
        needs_distances=True,
    )
    values = torch.tensor([[1.0, 2.0, 3.0]])
    assert nearest(values, None, torch.tensor([[0.5, 0.1, 0.9]])).item() == 2.0


class _IgnoresDistances(nn.Module):
    name, needs_distances, delta = "inverse_distance", True, 1e-3

    def forward(self, values, valid=None, distances=None):
        if distances is None:
            raise ValueError("distances are needed")
        return Aggregator("mean")(values, valid, distances)  # checks their shape, then ignores them


class _DoesNotAskForDistances(nn.Module):
    name, needs_distances, delta = "inverse_distance", True, 1e-3

    def forward(self, values, valid=None, distances=None):
        if distances is None:
            return Aggregator("mean")(values, valid)
        return Aggregator("inverse_distance")(values, valid, distances)


@pytest.mark.parametrize(
    "broken, message",
    [
        (_IgnoresDistances(), "inverse_distance differs from the naive reference"),
        (_DoesNotAskForDistances(), "no distances] expected ValueError"),
    ],
)
def test_check_aggregator_catches_weighting_violations(broken, message):
    with pytest.raises(AssertionError, match=message):
        check_aggregator(broken)


def test_inverse_distance_mean_sums_in_order():
    # Same bits as the loop it documents (acc = acc + w_j v_j), for any values.
    values = torch.tensor([[1e8, 1.0, -1e8, 3.0]])
    distances = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    valid = torch.ones_like(values, dtype=torch.bool)
    w = 1.0 / (distances + 1e-3)
    total = weight = torch.zeros(1)
    for j in range(4):
        total, weight = total + w[:, j] * values[:, j], weight + w[:, j]
    assert torch.equal(inverse_distance_mean(values, valid, distances), total / weight)
