"""Conformance checkers for matchers, aggregators and policies, as PettingZoo ships ``parallel_api_test``.

A new implementation is tested by one call::

    from lazyq_torch.testing import check_aggregator, check_matcher, check_policy
    check_matcher(lambda: MyMatcher(seed=0), device="cpu")
    check_aggregator(MyAggregator())
    check_policy(lambda: MyPolicy(memory, seed=0))

Each checker compares against a small brute-force reference and raises ``AssertionError`` naming
the scenario and what differed. They never use ``assert`` statements, so they also check under
``python -O``. This package imports nothing from the simulator, the memory or the policies.

One module per contract: :mod:`~lazyq_torch.testing.matchers` (:func:`check_matcher`),
:mod:`~lazyq_torch.testing.search` (one search result against brute force),
:mod:`~lazyq_torch.testing.aggregators` and :mod:`~lazyq_torch.testing.policies`; every name is
imported from here.
"""

# In the order of the API reference: one search result, the matcher, the aggregator, the policy contract.
from lazyq_torch.testing.search import RTOL, ATOL, reference_distances, check_search_result
from lazyq_torch.testing.matchers import check_matcher
from lazyq_torch.testing.aggregators import reference_reduction, check_aggregator, reference_inverse_distance
from lazyq_torch.testing.policies import sensor_situations, check_policy

__all__ = [
    "RTOL",
    "ATOL",
    "reference_distances",
    "check_search_result",
    "check_matcher",
    "reference_reduction",
    "check_aggregator",
    "reference_inverse_distance",
    "sensor_situations",
    "check_policy",
]
