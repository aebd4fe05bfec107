"""The aggregator contract (:mod:`lazyq_torch.aggregators`): :func:`check_aggregator`, and the
naive per-row references it compares with (:func:`reference_reduction` for min / mean / max,
:func:`reference_inverse_distance` for the distance-weighted mean).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from lazyq_torch.testing._asserts import raises_value_error, require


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
        require(isinstance(output, Tensor), f"{where} the aggregator must return a tensor, got {type(output).__name__}")
        require(tuple(output.shape) == batch, f"{where} output shape must be (*) = {batch}, got {tuple(output.shape)}")
        require(output.is_floating_point(), f"{where} output must be floating point, got {output.dtype}")
        require(output.device == values.device, f"{where} output must be on the values' device")
        empty = ~valid.any(dim=-1)
        require(
            bool((output[empty] == float("-inf")).all()),
            f"{where} rows without a valid entry must give -inf, got {output[empty].tolist()}",
        )
        if name in ("min", "mean", "max"):
            expected = reference_reduction(name, values, valid)
            require(
                bool(torch.isclose(output.cpu().to(torch.float64), expected, rtol=1e-6, atol=1e-6).all()),
                f"{where} {name} differs from the naive reference:\ngot {output}\nexpected {expected}",
            )
        if weighted:
            raises_value_error(
                f"batch {batch}, no distances",
                lambda values=values, valid=valid: aggregator(values, valid),
                ["distances"],
            )
            raises_value_error(
                f"batch {batch}, distances of another shape",
                lambda values=values, valid=valid, distances=distances: aggregator(
                    values, valid, distances=distances[..., :-1]
                ),
                ["distances"],
            )
            if name == "inverse_distance":
                expected = reference_inverse_distance(values, valid, distances, float(aggregator.delta))
                require(
                    bool(torch.isclose(output.cpu().to(torch.float64), expected, rtol=1e-5, atol=1e-6).all()),
                    f"{where} inverse_distance differs from the naive reference:\ngot {output}\nexpected {expected}",
                )
                flat = aggregator(values, valid, distances=torch.full_like(distances, 0.7))
                mean = reference_reduction("mean", values, valid)
                require(
                    bool(torch.isclose(flat.cpu().to(torch.float64), mean, rtol=1e-5, atol=1e-6).all()),
                    f"{where} equal distances must give the plain mean:\ngot {flat}\nexpected {mean}",
                )
        perturbed = values.masked_fill(~valid, 100.0)
        far = distances.masked_fill(~valid, 1e6)
        require(
            torch.equal(aggregate(perturbed, valid), output) and torch.equal(aggregate(values, valid, far), output),
            f"{where} invalid entries must be ignored (changing them changed the result)",
        )
        permutation = torch.randperm(k, generator=generator)
        permuted = aggregate(values[..., permutation], valid[..., permutation], distances[..., permutation])
        require(
            bool(torch.isclose(permuted, output, rtol=1e-6, atol=1e-6, equal_nan=True).all()),
            f"{where} the result must not depend on the order of the k entries",
        )
        all_valid = aggregate(values, torch.ones_like(valid))
        require(
            torch.equal(aggregate(values, None), all_valid),
            f"{where} valid=None must mean every entry is valid",
        )
        single = aggregate(values[..., :1], torch.ones_like(valid[..., :1]), distances[..., :1])
        require(
            bool(torch.isclose(single, values[..., 0], rtol=1e-6, atol=1e-6).all()),
            f"{where} k = 1 must return the single value (plain nearest-neighbour lazy Q-learning)",
        )
        utilities = values.round().to(torch.int8)
        require(
            bool(torch.isclose(aggregate(utilities, valid), aggregate(utilities.float(), valid), equal_nan=True).all()),
            f"{where} int8 utilities must give the same result as their float values",
        )
        raises_value_error(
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
