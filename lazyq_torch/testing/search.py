"""One ``search(queries, k)`` result of a matcher against brute force, up to ties.

:func:`reference_distances` is the float64 brute-force reference; :func:`check_search_result`
checks a result's shapes, dtypes, device, order, padding and distances against it.
:func:`~lazyq_torch.testing.check_matcher` calls it for every scenario; a test of a single
search can call it directly.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lazyq_torch.testing._asserts import require

RTOL = 1e-5
"""Relative tolerance of distances against the float64 brute-force reference."""
ATOL = 1e-6
"""Absolute tolerance of distances (the reference's zero distances are exact)."""


def reference_distances(keys: Tensor, queries: Tensor, p: float = 1.0) -> Tensor:
    """Brute-force distances (B, N) float64 on CPU of ``queries`` (B, D) to ``keys`` (N, D).

    The naive broadcast sum of absolute differences for p = 1, ``torch.cdist`` in float64 otherwise.
    """
    keys = torch.as_tensor(keys).detach().to("cpu", torch.float32).to(torch.float64)
    queries = torch.as_tensor(queries).detach().to("cpu", torch.float32).to(torch.float64)
    if p == 1.0:
        return (queries[:, None, :] - keys[None, :, :]).abs().sum(dim=-1)
    return torch.cdist(queries, keys, p=p, compute_mode="donot_use_mm_for_euclid_dist")


def check_search_result(
    scenario: str,
    keys: Tensor,
    queries: Tensor,
    k: int,
    distances: Tensor,
    indices: Tensor,
    *,
    exact: bool = True,
    p: float = 1.0,
) -> None:
    """Check one ``search(queries, k)`` result against brute force, up to ties.

    Checks the shapes (B, k), dtypes (float32, int64) and device (the queries'), ascending rows,
    ``+inf`` / ``-1`` padding after the real results, distinct indices per row, that each returned
    index's true distance equals the returned distance, and (``exact``) that the returned
    distances are the sorted brute-force ones (so the index sets agree up to ties).

    Args:
        scenario: name used in error messages.
        keys: (N, D) every key added, in order.
        queries: (B, D) the queries searched.
        k: the k searched.
        distances: (B, k) returned distances.
        indices: (B, k) returned indices.
        exact: False for approximate matchers: fewer than min(k, N) real results are allowed.
        p: Minkowski exponent of the matcher (1 for the L1 contract).

    Raises:
        AssertionError: naming the scenario and the first property violated.
    """
    where = f"[{scenario}, k={k}]"
    require(isinstance(distances, Tensor) and isinstance(indices, Tensor), f"{where} search must return torch tensors")
    queries_tensor = torch.as_tensor(queries)
    n_queries, n_keys = int(queries_tensor.shape[0]), int(torch.as_tensor(keys).shape[0])
    require(
        tuple(distances.shape) == (n_queries, k) and tuple(indices.shape) == (n_queries, k),
        f"{where} expected distances and indices of shape (B, k) = {(n_queries, k)}, "
        f"got {tuple(distances.shape)} and {tuple(indices.shape)}",
    )
    require(distances.dtype == torch.float32, f"{where} distances must be float32, got {distances.dtype}")
    require(indices.dtype == torch.int64, f"{where} indices must be int64, got {indices.dtype}")
    require(
        distances.device == queries_tensor.device and indices.device == queries_tensor.device,
        f"{where} results must be on the queries' device {queries_tensor.device}, "
        f"got {distances.device} / {indices.device}",
    )
    distances, indices = distances.cpu().to(torch.float64), indices.cpu()
    require(
        bool((distances[:, 1:] >= distances[:, :-1]).all()),
        f"{where} distances must be ascending per row:\n{distances}",
    )

    real = indices >= 0
    n_real = real.sum(dim=1)
    require(
        bool((real[:, 1:] <= real[:, :-1]).all()), f"{where} padding (-1) must come after every real index:\n{indices}"
    )
    require(
        bool(torch.isinf(distances[~real]).all() and (distances[~real] > 0).all()),
        f"{where} padded entries (index -1) must have distance +inf:\n{distances}\n{indices}",
    )
    require(
        bool(torch.isfinite(distances[real]).all()), f"{where} real entries must have finite distances:\n{distances}"
    )
    require(bool((indices < n_keys).all()), f"{where} indices must be < ntotal = {n_keys}:\n{indices}")
    expected_real = min(k, n_keys)
    if exact:
        require(
            bool((n_real == expected_real).all()),
            f"{where} an exact matcher must return min(k, N) = {expected_real} real results per row, "
            f"got {n_real.tolist()}",
        )
    else:
        require(bool((n_real <= expected_real).all()), f"{where} more than min(k, N) = {expected_real} real results")
    sorted_indices = indices.sort(dim=1).values
    duplicated = (sorted_indices[:, 1:] == sorted_indices[:, :-1]) & (sorted_indices[:, 1:] >= 0)
    require(not bool(duplicated.any()), f"{where} indices in a row must be distinct:\n{indices}")
    if n_keys == 0 or n_queries == 0:
        return

    reference = reference_distances(keys, queries_tensor, p)
    true_distances = reference.gather(1, indices.clamp(min=0))
    require(
        bool(torch.isclose(distances[real], true_distances[real], rtol=RTOL, atol=ATOL).all()),
        f"{where} returned distances must be the true distances of the returned indices "
        f"(max error {(distances[real] - true_distances[real]).abs().max().item():.3g}):\n"
        f"returned {distances}\ntrue {true_distances}",
    )
    if exact:
        expected = reference.sort(dim=1).values[:, :expected_real]
        got = distances[:, :expected_real]
        require(
            bool(torch.isclose(got, expected, rtol=RTOL, atol=ATOL).all()),
            f"{where} distances differ from the sorted brute-force distances "
            f"(max error {(got - expected).abs().max().item():.3g}):\nreturned {got}\nexpected {expected}",
        )
