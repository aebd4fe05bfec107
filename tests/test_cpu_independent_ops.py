"""Which torch float ops the default CPU paths of the paper's experiments still run.

The committed `results/` reproduce bit for bit on one machine; across CPUs what can change them
is a torch CPU kernel whose float results depend on the vector unit (a reduction whose
accumulation order follows the vector width, a transcendental function approximated per ISA).
The simulator, the baselines and the lazy-Q decision run in the compiled kernels (the same bits
on every SIMD path: tests/test_portability.py), so a rollout of each policy the paper's figures
use may leave torch only the ops below: exact elementwise arithmetic and selections, the
performance metric's mean over steps (of the fractions k / M), and the cos / sin of the
headings (torch's vectorised SLEEF functions: the same bits for every tensor layout on this
AVX2 machine; not compared with an AVX-512 build). A new float op in these loops fails here, so
its effect on reproducibility is decided, not inherited (the torch formulas of A-CMOMMT, for
one, would bring sum, vector_norm and atan2). And the rollouts come out the same with torch's
generic CPU kernels (``ATEN_CPU_CAPABILITY=default``) as with its AVX2 ones,
which the kernels-off torch path does not (checked by hand: its digests differ).
"""

from __future__ import annotations

import collections
import functools

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from lazyq_torch.aggregators import Aggregator
from lazyq_torch.experiments.runner import rollout
from lazyq_torch.matchers import kernels
from lazyq_torch.memory import explore
from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy, LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT

pytestmark = pytest.mark.skipif(not kernels.available(), reason="the compiled kernels are not built")

# Exact in IEEE arithmetic whatever the vector width (or no arithmetic at all).
EXACT = {
    "add.Tensor",
    "sub.Tensor",
    "mul.Tensor",
    "div.Tensor",
    "neg.default",
    "abs.default",
    "sqrt.default",
    "where.self",
    "clamp.Tensor",
    "clamp.default",
    "clamp_min.default",
    "clamp_max.default",
    "remainder.Scalar",
    "remainder.Tensor",
    "lt.Scalar",
    "lt.Tensor",
    "le.Scalar",
    "le.Tensor",
    "gt.Scalar",
    "gt.Tensor",
    "ge.Scalar",
    "ge.Tensor",
    "eq.Scalar",
    "eq.Tensor",
    "ne.Scalar",
    "ne.Tensor",
    "aminmax.default",
    "min.default",
    "max.default",
    "isfinite.default",
    "isnan.default",
    "floor.default",
    "round.default",
    # data movement and views
    "copy_.default",
    "clone.default",
    "select.int",
    "slice.Tensor",
    "view.default",
    "alias.default",
    "unsqueeze.default",
    "expand.default",
    "stack.default",
    "cat.default",
    "t.default",
    "transpose.int",
    "detach.default",
    "lift_fresh.default",
    "_local_scalar_dense.default",
    "_to_copy.default",
    "index.Tensor",
    "index_put_.default",
    "new_zeros.default",
    "new_empty.default",
    "empty_like.default",
    "zeros_like.default",
    "fill_.Scalar",
    "contiguous.default",
    "reshape.default",
    "_unsafe_view.default",
    "repeat_interleave.self_int",
}
# Float ops kept on purpose (see the module docstring).
KNOWN = {"cos.default", "sin.default", "mean.dim", "mean.default"}


class FloatOps(TorchDispatchMode):
    """Counts the ATen ops that take a floating-point tensor."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        leaves = torch.utils._pytree.tree_leaves((args, kwargs))
        if any(isinstance(a, torch.Tensor) and a.dtype.is_floating_point for a in leaves):
            self.ops[str(func).removeprefix("aten.")] += 1
        return out


POLICIES = ("acmommt", "center_of_gravity", "lazy_q collective", "lazy_q cooperative", "random")


@functools.lru_cache(maxsize=None)
def _team_memory():
    return explore(CMOMMT(2, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 60)


def _policies():
    """Makers of the policies named in :data:`POLICIES` (the memory explored on first use, not
    while the tests are collected)."""
    memory = _team_memory()
    return {
        "random": lambda: RandomPolicy(0.05),
        "center_of_gravity": CenterOfGravityPolicy,
        "acmommt": ACMOMMTPolicy,
        "lazy_q cooperative": lambda: LazyQPolicy(
            memory, matcher="auto", aggregator=Aggregator("min"), set_size=5, seed=0
        ),
        "lazy_q collective": lambda: LazyQPolicy(
            memory, matcher="auto", aggregator=Aggregator("min"), set_size=1, situation_dim=16, seed=0
        ),
    }


@pytest.mark.parametrize("name", POLICIES)
def test_rollouts_use_only_vector_width_independent_float_ops(name):
    makers = _policies()
    assert sorted(makers) == list(POLICIES)
    policy = makers[name]()
    sim = CMOMMT(6, 5, 15, arena_radius=4.0, seed=2)
    rollout(sim, policy, 3, seed=2)  # builds the kernels and the matcher's indexes outside the count
    mode = FloatOps()
    with mode:
        result = rollout(sim, policy, 12, seed=2)
    assert result.performance.shape == (6,)
    used = set(mode.ops)
    assert used - EXACT - KNOWN == set(), (name, sorted(used - EXACT - KNOWN))
    assert {"cos.default", "sin.default"} <= used  # the census sees the simulator's torch ops


ROLLOUTS = """
import hashlib, sys, torch
sys.path.insert(0, {tests!r})
import test_cpu_independent_ops as t
from lazyq_torch.experiments.runner import rollout
from lazyq_torch.sim import CMOMMT
torch.set_num_threads(1)
digest = hashlib.sha256()
for name, make in sorted(t._policies().items()):
    sim = CMOMMT(6, 5, 15, arena_radius=4.0, seed=2)
    result = rollout(sim, make(), 40, seed=2, record_trajectories=True)
    for tensor in (result.performance, result.robot_pos, result.target_pos):
        digest.update(tensor.numpy().tobytes())
print(torch.backends.cpu.get_cpu_capability(), digest.hexdigest())
"""


@pytest.mark.skipif(
    torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"), reason="torch's AVX2 CPU kernels do not run here"
)
def test_rollouts_are_the_same_with_torch_s_generic_cpu_kernels():
    """The same rollouts (performance and every position) with torch's AVX2 CPU kernels
    (``ATEN_CPU_CAPABILITY=avx2``, also on an AVX-512 machine) and with its generic ones
    (``default``): what the ops above leave to torch does not follow the vector unit, here at
    least (the kernels-off torch path's rollouts differ between the two)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = ROLLOUTS.format(tests=str(Path(__file__).parent))
    outputs = {}
    for capability in ("default", "avx2"):
        env = dict(os.environ, ATEN_CPU_CAPABILITY=capability)
        run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
        outputs[capability] = run.stdout.split()
    assert outputs["default"][0] == "DEFAULT" and outputs["avx2"][0] == "AVX2", outputs
    assert outputs["default"][1] == outputs["avx2"][1]
