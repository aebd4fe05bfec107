"""Checks of a job against this machine and across nodes: the device, sizes that cannot fit in
memory, and the memory files (readable, used by the job, enough entries)."""

from __future__ import annotations

import math
import os
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from lazyq_torch.config.schema import RUNNER_SCHEMAS, fail, walk


def check_device(cfg: DictConfig) -> None:
    device = cfg.get("device", "cpu")
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        fail("device", device, "a torch device such as cpu, cuda or cuda:0")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA device is available"
            fail("device", device, f"cpu on this machine ({build})")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            fail("device", device, f"cpu or cuda:0..cuda:{torch.cuda.device_count() - 1} on this machine")
    elif parsed.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            fail("device", device, "cpu on this machine (MPS is not available)")
    elif parsed.type != "cpu":
        fail("device", device, "cpu, cuda or cuda:N (or mps)")


def _largest(cfg: DictConfig, names: tuple[str, ...], default: int = 1) -> tuple[str, int]:
    """(dotted path, value) of the largest numeric value under any of ``names``, lists included."""
    best = ("", default)
    for path, name, value in walk(cfg, ""):
        if (
            name in names
            and not path.startswith("hydra.")
            and isinstance(value, (int, float))
            and not isinstance(value, bool)
            and math.isfinite(value)
            and value > best[1]
        ):
            best = (path.split("[")[0], int(value))
    return best


def check_sizes(cfg: DictConfig) -> None:
    """Refuse worlds, rollouts and memories that cannot fit in memory (an estimate of the largest tensors).

    Per environment the simulator and the hand-written policies hold a few (R, M) and (R, R)
    tensors (offsets, distances, masks) and the (R, 2S) situations; a rollout records 20 bytes
    per environment and step (observed fraction, count, reward); an explored memory holds
    T * E * R entries of two (2S,) situations, an action, a utility and a count.
    """
    from lazyq_torch.checks import available_memory_bytes

    available = available_memory_bytes()
    if available is None:
        return
    env_key, n_envs = _largest(cfg, ("n_envs",))
    runs_key, n_runs = _largest(cfg, ("n_runs", "n_runs_lazy", "n_runs_baselines"))
    radii = OmegaConf.select(cfg, "experiment.radii")
    batched = n_runs * (len(radii) if isinstance(radii, (ListConfig, list)) and len(radii) else 1)
    if batched > n_envs:
        env_key, n_envs = runs_key, batched
    robots_key, n_robots = _largest(cfg, ("n_robots", "robots"))
    targets_key, n_targets = _largest(cfg, ("n_targets", "n_targets_max"))
    _, n_sectors = _largest(cfg, ("n_sectors",), 16)
    per_env = (
        20 * n_robots * n_targets
        + 20 * n_robots * n_robots
        + 12 * n_robots * 2 * n_sectors
        + 32 * (n_robots + n_targets)
    )
    needed = float(n_envs) * per_env
    if needed > available:
        key, value = max(((env_key, n_envs), (robots_key, n_robots), (targets_key, n_targets)), key=lambda kv: kv[1])
        fail(
            key or "sim",
            value,
            f"small enough to fit in memory: {n_envs} envs x {n_robots} robots x {n_targets} "
            f"targets need about {needed:.3g} bytes, more than the {available:.3g} bytes available",
        )
    for path, _, value in walk(cfg.get("experiment"), "experiment"):
        if (
            path.rsplit(".", 1)[-1] == "n_steps"
            and isinstance(value, int)
            and not isinstance(value, bool)
            and float(value) * n_envs * 20 > available
        ):
            fail(
                path,
                value,
                f"small enough to fit in memory: {value} steps x {n_envs} envs of per-step records "
                f"need about {float(value) * n_envs * 20:.3g} bytes, more than the {available:.3g} bytes available "
                f"(at most {available // (20 * n_envs)} steps)",
            )
    for path, node in _memory_nodes(cfg):
        if node.get("path") or not isinstance(node.get("n_steps"), int):
            continue
        sim = node.get("sim") or {}
        entries = float(node.n_steps) * int(sim.get("n_envs", 1) or 1) * int(sim.get("n_robots", 1) or 1)
        needed = entries * (2 * 2 * n_sectors * 4 + 8 + 1 + 2)
        if needed > available:
            fail(
                f"{path}.n_steps",
                node.n_steps,
                f"small enough to fit in memory: {entries:.3g} entries need about "
                f"{needed:.3g} bytes, more than the {available:.3g} bytes available",
            )


def _memory_nodes(cfg: DictConfig) -> list[tuple[str, DictConfig]]:
    """The lazy-memory nodes of a config: ``memory`` and every ``...memories.<name>``."""
    nodes = []
    if isinstance(cfg.get("memory"), DictConfig):
        nodes.append(("memory", cfg.memory))

    def visit(node: Any, path: str) -> None:
        if not isinstance(node, DictConfig):
            return
        for key in node.keys():
            value = node[key] if not OmegaConf.is_missing(node, key) else None
            sub = f"{path}.{key}" if path else str(key)
            if key == "memories" and isinstance(value, DictConfig):
                nodes.extend(
                    (f"{sub}.{name}", value[name]) for name in value.keys() if isinstance(value[name], DictConfig)
                )
            elif isinstance(value, DictConfig) and sub != "hydra":
                visit(value, sub)

    visit(cfg.get("experiment"), "experiment")
    return nodes


# Which runners read the top-level ``memory`` node: always, or through a lazy policy.
_MEMORY_RUNNERS = {
    "lazyq_torch.experiments.fig3_4.run_fig3",
    "lazyq_torch.experiments.fig3_4.run_fig4",
    "lazyq_torch.experiments.fig9.run",
    "lazyq_torch.experiments.beyond.run",
}
_POLICY_RUNNERS = {
    "lazyq_torch.experiments.compare.run",
    "lazyq_torch.experiments.fig2.run",
    "lazyq_torch.experiments.fig6_8.run",
}
_OWN_MEMORY_RUNNERS = {"lazyq_torch.experiments.fig11.run"}


def _is_lazy(node: Any) -> bool:
    return isinstance(node, DictConfig) and str(node.get("_target_", "")).endswith("LazyQPolicy")


def resolve_path(value: str) -> str:
    try:
        from hydra.utils import to_absolute_path

        return to_absolute_path(value)
    except (ImportError, ValueError):
        return os.path.abspath(value)


def check_memory_paths(cfg: DictConfig) -> None:
    """``memory.path`` (and ``experiment.memories.*.path``): a memory file, used by this job, large enough."""
    from lazyq_torch.memory import MemoryFileError, inspect_file

    runner = str(OmegaConf.select(cfg, "experiment.runner") or "")
    for path, node in _memory_nodes(cfg):
        value = node.get("path")
        if value in (None, ""):
            continue
        try:
            info = inspect_file(resolve_path(value))
        except MemoryFileError as err:
            fail(f"{path}.path", value, f"a lazy memory file ({err})")
        if path == "memory":
            schema = RUNNER_SCHEMAS.get(runner)
            needed = schema.entries(cfg.experiment) if schema is not None else None
            if needed is not None and info["n_entries"] < needed[0]:
                fail(
                    f"{path}.path",
                    value,
                    f"a memory of at least {needed[0]} entries ({needed[1]}); this file has {info['n_entries']}",
                )
    value = OmegaConf.select(cfg, "memory.path")
    if value in (None, ""):
        return
    if runner in _OWN_MEMORY_RUNNERS:
        fail(
            "memory.path",
            value,
            f"null with experiment={OmegaConf.select(cfg, 'experiment.name')}, which reads "
            "its memories from experiment.memories.<name>.path",
        )
    if runner in _MEMORY_RUNNERS:
        return
    if runner in _POLICY_RUNNERS:
        policies = [cfg.get("policy"), *((OmegaConf.select(cfg, "experiment.policies") or {}).values())]
        if not any(_is_lazy(node) for node in policies):
            target = str(OmegaConf.select(cfg, "policy._target_") or "?").rsplit(".", 1)[-1]
            fail(
                "memory.path",
                value,
                f"null: no policy of this job uses a memory (policy is {target}; "
                "a lazy policy such as policy=lazy_q does)",
            )
