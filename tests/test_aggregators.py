"""Aggregators against naive references, masks, fully-invalid rows (DESIGN §4, step 3)."""

from __future__ import annotations

import doctest

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import lazyq_torch.aggregators
from lazyq_torch.aggregators import REDUCTIONS, Aggregator
from lazyq_torch.testing import check_aggregator, reference_reduction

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
