"""The compiled kernels on every SIMD path (``lazyq_torch/csrc/lazyq_simd.h``): the same results
bit for bit, and C sources that compile for other machines.

* Each build setting (``LAZYQ_MARCH`` native, x86-64-v4 on an AVX-512 CPU, x86-64-v3, x86-64;
  x86-64 with ``-DLQ_FORCE_SCALAR``) builds every library in its own cache directory, in a
  subprocess, and runs a fixed workload: exact kNN searches with ties (sorted lists, heaps, dense
  selections, sparse and dense keys, many all-zero keys and queries) and on continuous keys (the
  min filter, on every path), a kernel IVF search, a simulator rollout and lazy-Q ``act`` steps
  (random ties, min aggregation: the pruned choice). The hashes of the outputs must agree, and
  each library must report the SIMD path its setting selects (AVX2 on an AVX-512 CPU too: the
  kernels have no AVX-512 code, and the loader builds ``native`` with ``-mno-avx512f`` there).
* Every ``.c`` of the package compiles for aarch64 (``python -m ziglang cc``, a cross compiler
  in a wheel), on the portable vector path there.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "lazyq_torch"

WORKLOAD = r"""
import hashlib, json, sys
import torch
torch.set_num_threads(1)
from lazyq_torch import native
from lazyq_torch.lazy import kernel as lazy_kernel
from lazyq_torch.matchers import KernelIVFMatcher, kernel_ivf, kernels
from lazyq_torch.memory import explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT, cmommt

digest = {}
def add(name, *tensors):
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().contiguous().numpy().tobytes())
    digest[name] = h.hexdigest()[:16]

g = torch.Generator().manual_seed(0)
# quantized keys: many exact distance ties; repeated rows; sparse keys (mostly zero columns)
dense = torch.randint(0, 4, (701, 32), generator=g).float() / 4
dense[300:340] = dense[:40]
sparse = dense * (torch.rand(701, 32, generator=g) < 0.08)
queries = torch.cat([dense[:20], torch.randint(0, 4, (23, 32), generator=g).float() / 4,
                     torch.zeros(3, 32)])
for name, keys in (("dense", dense), ("sparse", sparse)):
    packed = kernels.pack(keys)
    for width in (1, 5, 16, 17, 60, 400):
        add(f"topk_{name}_{width}", *kernels.l1_topk(queries, packed, keys.shape[0], width))
    add(f"distances_{name}", kernels.l1_distances(queries, packed, keys.shape[0]))
    for d in (7, 16):
        add(f"topk_{name}_d{d}", *kernels.l1_topk(queries[:, :d].contiguous(), kernels.pack(keys[:, :d]), 701, 10))
# continuous keys, signed and far from the origin: batched searches through the min filter
u = torch.Generator().manual_seed(1)
uniform, uniform_queries = torch.rand(1500, 32, generator=u) * 2 - 1, torch.rand(41, 32, generator=u) * 2 - 1
add("topk_uniform_10", *kernels.l1_topk(uniform_queries, kernels.pack(uniform), 1500, 10))
add("topk_uniform_shifted_16", *kernels.l1_topk(uniform_queries + 1000, kernels.pack(uniform + 1000), 1500, 16))
# half the keys all-zero and 17 zero queries (a memory's "nothing sensed"): rows whose w-th distance is 0
# stop early, in the block-column scan (sparse keys) and the min filter's fallbacks (dense keys)
zero_queries = torch.cat([torch.zeros(17, 32), queries, -uniform_queries[:9]])
for name, keys in (("sparse", sparse), ("dense", uniform[:701])):
    zeroed = keys.clone()
    zeroed[::2] = 0.0
    found = [kernels.l1_topk(zero_queries, kernels.pack(zeroed), 701, w) for w in (1, 10, 16, 40)]
    add(f"topk_zeros_{name}", *[t for pair in found for t in pair])
ivf = KernelIVFMatcher(nlist=8, nprobe=3, seed=0)
ivf.add(dense)
add("ivf", *ivf.search(queries, 7))
sparse_ivf = KernelIVFMatcher(nlist=8, nprobe=3, seed=0)  # the sparse layout (most components zero)
sparse_ivf.add(sparse)
add("ivf_sparse", *sparse_ivf.search(queries, 7))
assert sparse_ivf.sparse

sim = CMOMMT(4, 6, 9, arena_radius=2.0, seed=3, p_turn=0.3)
records = [sim.reset(seed=3)]
for _ in range(15):
    actions = torch.rand(4, 6, 2, generator=g) * 2.4 - 1.2
    step = sim.step(actions)
    records += [step.situations, step.observed, step.count, sim.robot_pos, sim.target_pos, sim.target_heading]
add("simulator", *records)

memory = explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 60)
world = CMOMMT(5, 6, 12, arena_radius=2.5, seed=2)
situations = world.reset()
for aggregator, set_size in (("min", 5), ("mean", 3)):
    policy = LazyQPolicy(memory, matcher="kernel", aggregator=aggregator, set_size=set_size, seed=4)
    outputs = []
    state = situations
    for _ in range(6):
        actions = policy.act(state)
        outputs.append(actions)
        state = world.step(actions).situations
    add(f"act_{aggregator}", *outputs)

print(json.dumps({"paths": {"knn": kernels.simd_path(), "decision": lazy_kernel.simd_path(),
                            "ivf": kernel_ivf.simd_path(), "simulator": cmommt.simd_path()},
                  "flags": native.build_flags(), "hashes": digest, "policy_path": policy.path}))
"""


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


X86_64_V3 = {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "movbe", "xsave"}
"""What an x86-64-v3 build needs of the CPU (besides lzcnt, reported as abm)."""


def _native_path(flags: set[str]) -> str:
    if "avx2" in flags:
        return "avx2"
    return "vector"


def _settings() -> list[tuple[str, str, str, str]]:
    """(name, LAZYQ_MARCH, LAZYQ_CFLAGS, expected path of the kNN library) for this machine."""
    flags = _cpu_flags()
    settings = [("native", "native", "", _native_path(flags))]
    if platform.machine() in ("x86_64", "AMD64"):
        if "avx512f" in flags:
            settings.append(("x86-64-v4", "x86-64-v4", "", "avx2"))
        if X86_64_V3 <= flags:
            settings.append(("x86-64-v3", "x86-64-v3", "", "avx2"))
        settings.append(("x86-64", "x86-64", "", "vector"))
        settings.append(("x86-64 scalar", "x86-64", "-DLQ_FORCE_SCALAR", "scalar"))
    return settings


def _sensing_path(path: str) -> str:
    """cmommt.c vectorises its sensing with AVX2 + FMA only (else its scalar loops)."""
    return path if path == "avx2" else "scalar"


def _one_setting_per_path(settings: list[tuple[str, str, str, str]]) -> list[tuple[str, str, str, str]]:
    """The first setting of each SIMD path: native, then x86-64 (vector) and the forced scalar
    build; x86-64-v3 and -v4 build the path native builds on an AVX2 CPU, with other flags."""
    paths: dict[str, tuple[str, str, str, str]] = {}
    for setting in settings:
        paths.setdefault(setting[3], setting)
    return list(paths.values())


NEEDS_A_COMPILER = pytest.mark.skipif(
    shutil.which(os.environ.get("CC") or "cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


@NEEDS_A_COMPILER
def test_every_simd_path_gives_the_same_results_bit_for_bit(tmp_path, isolated_build):
    """One build setting per SIMD path, side by side (3 builds at once: on 2 cores, faster than
    2 and then 1); every setting of this machine with -m slow."""
    settings = _one_setting_per_path(_settings())
    check_settings(tmp_path, settings, len(settings), isolated_build)


@pytest.mark.slow
@NEEDS_A_COMPILER
def test_every_build_setting_gives_the_same_results_bit_for_bit(tmp_path, isolated_build):
    check_settings(tmp_path, _settings(), 2, isolated_build)


def check_settings(tmp_path: Path, settings: list[tuple[str, str, str, str]], workers: int, run) -> None:
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {
            name: pool.submit(run, WORKLOAD, march, cflags, tmp_path / f"cache{i}")
            for i, (name, march, cflags, _) in enumerate(settings)
        }
        results = {name: future.result() for name, future in futures.items()}
    for i, (name, march, cflags, expected) in enumerate(settings):
        result = results[name]
        assert result["paths"] == {
            "knn": expected,
            "decision": expected,
            "ivf": expected,
            "simulator": _sensing_path(expected),
        }, name
        assert f"-march={march}" in result["flags"] and result["policy_path"] == "compiled", name
        built = sorted(p.name.split("_")[1] for p in (tmp_path / f"cache{i}").glob("lazyq_*.so"))
        assert built == ["cmommt", "decision", "hash", "ivf", "knn"], (name, built)  # its own builds, none shared
    reference = results[settings[0][0]]["hashes"]
    assert len(reference) == 27  # every output above
    for name, result in results.items():
        differing = sorted(key for key in reference if result["hashes"].get(key) != reference[key])
        assert not differing, f"{name} differs from {settings[0][0]} in {differing}"


def test_native_builds_the_avx2_path_on_avx512_cpus_and_the_forced_march_as_given(monkeypatch):
    from lazyq_torch import native

    avx512 = "flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw avx512vl"
    for cpu, march, extra in (
        (avx512, "", ["-mno-avx512f"]),
        (avx512, "native", ["-mno-avx512f"]),
        (avx512, "x86-64-v4", []),
        (avx512, "x86-64-v3", []),
        ("flags\t\t: fpu sse2 avx avx2 fma", "", []),
    ):
        monkeypatch.setattr(native.toolchain, "_cpu_signature", lambda cpu=cpu: cpu)
        monkeypatch.setenv("LAZYQ_MARCH", march)
        monkeypatch.setenv("LAZYQ_CFLAGS", "-DX=1")
        flags = native.build_flags()
        expected = [f"-march={march or 'native'}", *extra, "-DX=1"]
        assert flags[-len(expected) :] == expected and flags.count("-mno-avx512f") == len(extra), (cpu, march, flags)


# --- cross compilation ------------------------------------------------------------------------

AARCH64 = ["-target", "aarch64-linux-gnu", "-O3", "-std=gnu11", "-fno-fast-math", "-ffp-contract=off", "-fPIC"]


def _c_sources() -> list[Path]:
    return sorted(PACKAGE.rglob("*.c"))


def _includes(source: Path) -> list[str]:
    return [f"-I{PACKAGE / 'csrc'}", f"-I{source.parent}", f"-I{PACKAGE / 'matchers' / 'csrc'}"]


@pytest.mark.skipif(
    importlib.util.find_spec("ziglang") is None,
    reason="the ziglang module (a clang cross compiler: pip install ziglang, in the dev extras) is not installed",
)
def test_c_sources_compile_for_aarch64(tmp_path):
    zig = [sys.executable, "-m", "ziglang", "cc"]
    sources = _c_sources()
    assert {p.name for p in sources} >= {"hash.c", "knn.c", "ivf.c", "decision.c", "cmommt.c"}
    for source in sources:
        result = subprocess.run(
            [
                *zig,
                *AARCH64,
                *_includes(source),
                "-Werror=implicit-function-declaration",
                "-c",
                str(source),
                "-o",
                str(tmp_path / f"{source.stem}.o"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert result.returncode == 0, f"{source.relative_to(ROOT)}:\n{result.stderr[-3000:]}"
        assert (tmp_path / f"{source.stem}.o").stat().st_size > 0
    # the path taken there: the portable vector one (NEON through the vector extensions)
    probe = tmp_path / "probe.c"
    probe.write_text('#include "lazyq_simd.h"\nconst char* lq_probe_path = LQ_SIMD_PATH;\n')
    result = subprocess.run(
        [*zig, *AARCH64, f"-I{PACKAGE / 'csrc'}", "-dM", "-E", str(probe)], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    macros = set(re.findall(r"^#define (\w+)", result.stdout, flags=re.M))
    assert "__aarch64__" in macros and "LQ_SIMD_VECTOR" in macros
    assert not macros & {"LQ_SIMD_AVX512", "LQ_SIMD_AVX2", "LQ_SIMD_SCALAR"}
    assert re.search(r'^#define LQ_SIMD_PATH "vector"$', result.stdout, flags=re.M)
