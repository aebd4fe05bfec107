"""examples/mfec_cartpole.py: MFEC on CartPole learns, and uses only the matchers and aggregators."""

from __future__ import annotations

import ast
import importlib.util
import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "mfec_cartpole.py"
ALLOWED = ("lazyq_torch.matchers", "lazyq_torch.aggregators")
GROUND_FLOOR = ("lazyq_torch.native", "lazyq_torch.checks", "lazyq_torch.hashing", "lazyq_torch.files")
"""What the matchers themselves stand on (they import nothing else of the package)."""


@pytest.fixture(scope="module")
def mfec():
    spec = importlib.util.spec_from_file_location("mfec_cartpole", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def mean_and_standard_error(values) -> tuple[float, float]:
    values = np.asarray(values, dtype=np.float64)
    return float(values.mean()), float(values.std(ddof=1) / math.sqrt(values.size))


def test_mfec_beats_random_policy(mfec):
    # 40 episodes (about 12 s on 2 cores), scored on the last 20. Measured with the defaults on
    # seeds 0..7: last-20 means 385, 279, 240, 216, 386, 196, 233, 343 (standard errors 28-34);
    # the random policy's mean is about 22 (standard error about 2). The fixed seed 0 reaches
    # 385 +- 34, a z-score of about 10 against random. The thresholds sit well below every
    # seed's result, so they fail only when learning really broke: a mean above 4x the random
    # policy's (about 90, less than half the worst seed) and a gap of at least 4 standard errors
    # (the worst seed has 6).
    n_episodes, n_scored = 40, 20
    learned = mfec.train(n_episodes, seed=0)
    baseline = mfec.random_returns(n_episodes, seed=0)
    assert len(learned) == n_episodes and all(1 <= r <= 500 for r in learned)
    learned_mean, learned_se = mean_and_standard_error(learned[-n_scored:])
    random_mean, random_se = mean_and_standard_error(baseline[-n_scored:])
    assert 10 < random_mean < 40, f"random CartPole should average about 22, got {random_mean:.1f}"
    z_score = (learned_mean - random_mean) / math.hypot(learned_se, random_se)
    assert learned_mean > 4 * random_mean, (learned_mean, random_mean)
    assert z_score > 4, (learned_mean, learned_se, random_mean, random_se)


@pytest.mark.parametrize(
    "options",
    [
        dict(matcher="faiss_flat"),
        dict(aggregator="min", k=3),
        dict(projection_dim=8, capacity=50),
        dict(epsilon=1.0, epsilon_start=1.0),
        dict(aggregator="inverse_distance", matcher="kernel", capacity=40),
    ],
    ids=["faiss_flat", "min", "projection_and_small_capacity", "all_random", "inverse_distance_kernel"],
)
def test_train_options_run(mfec, options):
    returns = mfec.train(3, seed=1, **options)
    assert len(returns) == 3 and all(isinstance(r, float) and 1 <= r <= 500 for r in returns)


def test_train_is_deterministic_for_a_seed(mfec):
    assert mfec.train(4, seed=2) == mfec.train(4, seed=2)


def test_action_memory_max_update_dedup_and_capacity(mfec):
    memory = mfec.ActionMemory(dim=2, capacity=3, matcher="cdist", matcher_kwargs={"tie_break": "index"})
    assert memory.estimate(torch.zeros(1, 2), 1, mfec.Aggregator("mean")) == math.inf
    # A key repeated within one episode is stored once, with its larger return.
    memory.write(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), torch.tensor([1.0, 2.0, 5.0]))
    assert len(memory) == 2 and memory.matcher.ntotal == 2
    assert memory.estimate(torch.zeros(1, 2), 2, mfec.Aggregator("mean")) == 5.0  # exact match: stored return
    # Exact matches keep the max return and add nothing; the index is extended, not rebuilt.
    memory.write(torch.tensor([[0.0, 0.0], [1.0, 0.0]]), torch.tensor([3.0, 7.0]))
    assert len(memory) == 2 and memory.returns.tolist() == [5.0, 7.0]

    # Beyond the capacity new entries overwrite the oldest in place (matcher.replace), never a rebuild.
    def no_rebuild():
        raise AssertionError("a full memory must replace its oldest entries, not rebuild the index")

    memory.matcher.reset = no_rebuild
    memory.write(torch.tensor([[2.0, 0.0], [3.0, 0.0]]), torch.tensor([4.0, 6.0]))
    assert len(memory) == 3 and memory.matcher.ntotal == 3
    assert memory.keys[:, 0].tolist() == [3.0, 1.0, 2.0] and memory.returns.tolist() == [6.0, 7.0, 4.0]
    distances, indices = memory.matcher.search(torch.tensor([[0.0, 0.0]]), 3)
    assert indices.tolist() == [[1, 2, 0]] and distances.tolist() == [[1.0, 2.0, 3.0]]
    # No exact match: the aggregate of the k nearest returns.
    query = torch.tensor([[1.5, 0.0]])
    assert memory.estimate(query, 2, mfec.Aggregator("mean")) == pytest.approx(5.5)
    assert memory.estimate(query, 2, mfec.Aggregator("min")) == 4.0
    # NEC's weights 1 / (d + delta): the nearer entry counts more (both are at 0.5 here: the mean).
    assert memory.estimate(query, 2, mfec.Aggregator("inverse_distance")) == pytest.approx(5.5)
    assert memory.estimate(
        torch.tensor([[1.25, 0.0]]), 2, mfec.Aggregator("inverse_distance", delta=0.25)
    ) == pytest.approx((7.0 / 0.5 + 4.0 / 1.0) / (1 / 0.5 + 1 / 1.0))
    # The ring goes on: the next entry takes the row of the oldest one left, [1, 0].
    memory.write(torch.tensor([[4.0, 0.0]]), torch.tensor([1.0]))
    assert memory.keys[:, 0].tolist() == [3.0, 4.0, 2.0] and memory.returns.tolist() == [6.0, 1.0, 4.0]
    assert memory.matcher.search(torch.tensor([[4.0, 0.0]]), 1)[1].tolist() == [[1]]
    # More new entries than fit: the last ones are kept.
    memory.write(torch.arange(10.0, 15.0)[:, None] * torch.tensor([[1.0, 0.0]]), torch.arange(5.0))
    assert sorted(memory.keys[:, 0].tolist()) == [12.0, 13.0, 14.0] and memory.matcher.ntotal == 3


def test_discounted_returns(mfec):
    returns = mfec.discounted_returns([1.0, 1.0, 1.0], gamma=0.5)
    assert returns.tolist() == [1.75, 1.5, 1.0]


def test_imports_only_matchers_and_aggregators_from_lazyq_torch():
    # Statically: every `import lazyq_torch...` / `from lazyq_torch... import` of the file.
    imported = set()
    for node in ast.walk(ast.parse(EXAMPLE.read_text())):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            imported.add(node.module)
    ours = {name for name in imported if name.split(".")[0] == "lazyq_torch"}
    assert ours == set(ALLOWED), ours

    # Dynamically: loading the example must not pull in the simulator, memory, policies, ...
    # (that proves the matchers and aggregators stand alone, on the ground floor only, not only
    # that the file says so).
    code = textwrap.dedent(
        f"""
        import importlib.util, json, sys
        spec = importlib.util.spec_from_file_location("mfec_cartpole", {str(EXAMPLE)!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        print(json.dumps(sorted(name for name in sys.modules if name.split(".")[0] == "lazyq_torch")))
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    unexpected = [
        name
        for name in loaded
        if name != "lazyq_torch" and not any(name == a or name.startswith(a + ".") for a in ALLOWED + GROUND_FLOOR)
    ]
    assert not unexpected, f"the example pulled in {unexpected}"
