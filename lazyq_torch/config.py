"""Validation of a composed config before any work (a bad value names its key and the allowed range).

Rules are keyed by the option's name, wherever it appears in the tree (``sim.arena_radius``,
``experiment.memory.sim.arena_radius``, a policy inside ``experiment.policies``...), so a new
config file is checked without registering it. Cross-field rules follow.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Iterator, Optional

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf


class ConfigError(ValueError):
    """A config value outside its allowed range; the message is one line naming key and range."""


@dataclass(frozen=True)
class Rule:
    kind: str  # "int", "float", "bool", "choice"
    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = False
    high_open: bool = False
    nullable: bool = False
    choices: tuple = ()

    def describe(self) -> str:
        if self.kind == "choice":
            return "one of " + ", ".join(map(str, self.choices))
        if self.kind == "bool":
            return "true or false"
        number = (lambda v: str(int(v))) if self.kind == "int" else (lambda v: f"{v:g}")
        lo = "-inf" if self.low is None else number(self.low)
        hi = "inf" if self.high is None else number(self.high)
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high_open or self.high is None else "]"
        what = "an integer in " if self.kind == "int" else "a number in "
        return what + f"{left}{lo}, {hi}{right}" + (" or null" if self.nullable else "")

    def accepts(self, value: Any) -> bool:
        if value is None:
            return self.nullable
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "choice":
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind == "int" and int(value) != value:
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            return False
        return True


def _positive(kind: str = "float", **kw) -> Rule:
    return Rule(kind, low=0, low_open=True, **kw)


_PROB = Rule("float", low=0, high=1)

RULES: dict[str, Rule] = {
    # Seeds are 32-bit (the counter-based draws take seed mod 2**32): larger ones would repeat smaller ones.
    "seed": Rule("int", low=0, high=2**32, high_open=True),
    "n_threads": Rule("int", low=1, nullable=True),
    "n_envs": Rule("int", low=1),
    "n_robots": Rule("int", low=1),
    "n_targets": Rule("int", low=0),
    "n_sectors": Rule("int", low=1),
    "arena_radius": _positive(),
    "sensor_range": _positive(),
    "robot_max_speed": Rule("float", low=0),
    "target_max_speed": Rule("float", low=0),
    "p_turn": _PROB,
    "p_change": _PROB,
    "wander_p_change": _PROB,
    "static_targets": Rule("bool"),
    "allow_fast_targets": Rule("bool"),
    "tensorboard": Rule("bool"),
    "derive_seed": Rule("bool"),
    "n_steps": Rule("int", low=1),
    "n_runs": Rule("int", low=1),
    "n_runs_lazy": Rule("int", low=1),
    "n_candidates": Rule("int", low=1),
    "set_size": Rule("int", low=1),
    "action_weight": Rule("float", low=0),
    "situation_dim": Rule("int", low=1, nullable=True),
    "nlist": Rule("int", low=1),
    "nprobe": Rule("int", low=1),
    "reduction": Rule("choice", choices=("min", "mean", "max")),
    "size": Rule("int", low=1),
    "memory_sizes": Rule("int", low=1),
    "sizes": Rule("int", low=1),
    "set_sizes": Rule("int", low=1),
    "robots": Rule("int", low=1),
    "radii": _positive(),
    "n_targets_min": Rule("int", low=0),
    "n_targets_max": Rule("int", low=0),
    "target_repel_until": Rule("float", low=0, high=1, low_open=True),
    "target_full_from": Rule("float", low=0, high=1, low_open=True),
    "robot_full_until": Rule("float", low=0),
    "robot_zero_at": _positive(),
    "robot_weight": Rule("float", low=0),
    "shared_target_weight": _PROB,
    "progress": Rule("choice", choices=("auto", True, False)),
    # lazy variants: stage options of LazyQPolicy (lazyq_torch/lazy, docs/beyond.md)
    "utility": Rule("choice", choices=("sign", "count")),
    "discount": Rule("float", low=0, high=1, high_open=True),
    "n_sweeps": Rule("int", low=0),
    "candidates": Rule("choice", choices=("memory", "grid")),
    "grid_rotations": Rule("int", low=1),
    "grid_forwards": Rule("int", low=1),
    "order": Rule("choice", choices=("nearest", "mean")),
    "baseline": Rule("choice", choices=("none", "situation")),
    "baseline_size": Rule("int", low=1),
    "aggregator": Rule("choice", choices=("min", "mean", "max")),  # a lazy policy's own (a leaf, not the group)
    "set_size_rule": Rule("choice", choices=("fixed", "coherence")),
    "coherence_set_sizes": Rule("int", low=1),
    "ring_smoothing": Rule("float", low=0),
    # a learned situation embedding (situation_transform: lazyq_torch/lazy/learned.py)
    "embedding": Rule("choice", choices=("linear", "mlp", "ring")),
    "objective": Rule("choice", choices=("count", "utility", "transition", "inverse", "bisimulation")),
    "scale": Rule("choice", choices=("input", "learned")),
    "embedding_dim": Rule("int", low=1, nullable=True),
    "hidden_dim": Rule("int", low=1),
    "train_steps": Rule("int", low=1),
    "learning_rate": _positive(),
    "weight_decay": Rule("float", low=0),
    "batch_size": Rule("int", low=1),
    "max_train_entries": Rule("int", low=2),
    "bandwidth": _positive(),
    "n_runs_baselines": Rule("int", low=1),
    "memory_size": Rule("int", low=1),
    # experiment=fidelity (lazyq_torch/experiments/fidelity.py): the paper's open choices
    "max_rotation": Rule("float", low=0, high=1),
    "sensor_encoding": Rule("choice", choices=("proximity", "distance", "distance_zero")),
    "explore_arena_radius": _positive(),
    "team_arena_radius": _positive(),
    "explore_static_targets": Rule("bool"),
    "skip_unaffected": Rule("bool"),
    "n_memories": Rule("int", low=2),
    "n_replicates": Rule("int", low=1),
    "positive_set_size": Rule("int", low=2),
    "n_bootstrap": Rule("int", low=100),
}


def _walk(node: Any, path: str) -> Iterator[tuple[str, str, Any]]:
    """(dotted path, key name, value) of every leaf, list elements included."""
    if isinstance(node, DictConfig):
        for key in node.keys():
            if str(key).startswith("_"):
                continue
            value = node[key] if not OmegaConf.is_missing(node, key) else "???"
            sub = f"{path}.{key}" if path else str(key)
            if isinstance(value, DictConfig):
                yield from _walk(value, sub)
            elif isinstance(value, (ListConfig, list, tuple)):  # resolvers may return plain lists
                yield from _walk_list(value, sub, str(key))
            else:
                yield sub, str(key), value


def _walk_list(node: Any, path: str, name: str) -> Iterator[tuple[str, str, Any]]:
    for i, value in enumerate(node):
        if isinstance(value, DictConfig):
            yield from _walk(value, f"{path}[{i}]")
        elif isinstance(value, (ListConfig, list, tuple)):
            yield from _walk_list(value, f"{path}[{i}]", name)
        else:
            yield f"{path}[{i}]", name, value


def fail(key: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"{key}={value!r} is not allowed: must be {allowed}")


def validate(cfg: DictConfig) -> None:
    """Check every option of a composed config; raise :class:`ConfigError` on the first bad one."""
    for path, name, value in _walk(cfg, ""):
        if path.startswith("hydra."):
            continue
        if value == "???":
            fail(path, value, "set (it is mandatory)")
        rule = RULES.get(name)
        if rule is not None and not rule.accepts(value):
            fail(path, value, rule.describe())
    _check_device(cfg)
    _check_speeds(cfg, "sim")
    _check_sizes(cfg)
    _check_memory_paths(cfg)
    # Ordered pairs: (smaller key, larger key) within the same node, wherever the node is.
    ordered = {"target_repel_until": "target_full_from", "robot_full_until": "robot_zero_at",
               "n_targets_min": "n_targets_max"}
    for path, name, value in _walk(cfg, ""):
        if name in ordered:
            parent = path.rsplit(".", 1)[0]
            other = OmegaConf.select(cfg, f"{parent}.{ordered[name]}")
            strict = name != "n_targets_min"
            if other is not None and not (value < other or (not strict and value == other)):
                fail(path, value, f"{'<' if strict else '<='} {parent}.{ordered[name]}={other}")


def _check_device(cfg: DictConfig) -> None:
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
    for path, name, value in _walk(cfg, ""):
        if name in names and not path.startswith("hydra.") and isinstance(value, (int, float)) \
                and not isinstance(value, bool) and math.isfinite(value) and value > best[1]:
            best = (path.split("[")[0], int(value))
    return best


def _check_sizes(cfg: DictConfig) -> None:
    """Refuse worlds and memories that cannot fit in memory (an estimate of the largest tensors).

    Per environment the simulator and the hand-written policies hold a few (R, M) and (R, R)
    tensors (offsets, distances, masks) and the (R, 2S) situations; an explored memory holds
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
    per_env = 20 * n_robots * n_targets + 20 * n_robots * n_robots + 12 * n_robots * 2 * n_sectors \
        + 32 * (n_robots + n_targets)
    needed = float(n_envs) * per_env
    if needed > available:
        key, value = max(((env_key, n_envs), (robots_key, n_robots), (targets_key, n_targets)), key=lambda kv: kv[1])
        fail(key or "sim", value, f"small enough to fit in memory: {n_envs} envs x {n_robots} robots x {n_targets} "
             f"targets need about {needed:.3g} bytes, more than the {available:.3g} bytes available")
    for path, node in _memory_nodes(cfg):
        if node.get("path") or not isinstance(node.get("n_steps"), int):
            continue
        sim = node.get("sim") or {}
        entries = float(node.n_steps) * int(sim.get("n_envs", 1) or 1) * int(sim.get("n_robots", 1) or 1)
        needed = entries * (2 * 2 * n_sectors * 4 + 8 + 1 + 2)
        if needed > available:
            fail(f"{path}.n_steps", node.n_steps, f"small enough to fit in memory: {entries:.3g} entries need about "
                 f"{needed:.3g} bytes, more than the {available:.3g} bytes available")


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
                nodes.extend((f"{sub}.{name}", value[name]) for name in value.keys()
                             if isinstance(value[name], DictConfig))
            elif isinstance(value, DictConfig) and sub != "hydra":
                visit(value, sub)

    visit(cfg.get("experiment"), "experiment")
    return nodes


# Which runners read the top-level ``memory`` node: always, or through a lazy policy.
_MEMORY_RUNNERS = {"lazyq_torch.experiments.fig3_4.run_fig3", "lazyq_torch.experiments.fig3_4.run_fig4",
                   "lazyq_torch.experiments.fig9.run", "lazyq_torch.experiments.beyond.run"}
_POLICY_RUNNERS = {"lazyq_torch.experiments.compare.run", "lazyq_torch.experiments.fig2.run",
                   "lazyq_torch.experiments.fig6_8.run"}
_OWN_MEMORY_RUNNERS = {"lazyq_torch.experiments.fig11.run"}


def _is_lazy(node: Any) -> bool:
    return isinstance(node, DictConfig) and str(node.get("_target_", "")).endswith("LazyQPolicy")


def _resolve_path(value: str) -> str:
    try:
        from hydra.utils import to_absolute_path

        return to_absolute_path(value)
    except (ImportError, ValueError):
        return os.path.abspath(value)


def _check_memory_paths(cfg: DictConfig) -> None:
    """``memory.path`` (and ``experiment.memories.*.path``): a memory file, used by this job."""
    from lazyq_torch.memory import MemoryFileError, inspect_file

    for path, node in _memory_nodes(cfg):
        value = node.get("path")
        if value in (None, ""):
            continue
        if not isinstance(value, str):
            fail(f"{path}.path", value, "null or the path of a lazy memory file (.safetensors)")
        try:
            inspect_file(_resolve_path(value))
        except MemoryFileError as err:
            fail(f"{path}.path", value, f"a lazy memory file ({err})")
    value = OmegaConf.select(cfg, "memory.path")
    if value in (None, ""):
        return
    runner = str(OmegaConf.select(cfg, "experiment.runner") or "")
    if runner in _OWN_MEMORY_RUNNERS:
        fail("memory.path", value, f"null with experiment={OmegaConf.select(cfg, 'experiment.name')}, which reads "
             "its memories from experiment.memories.<name>.path")
    if runner in _MEMORY_RUNNERS:
        return
    if runner in _POLICY_RUNNERS:
        policies = [cfg.get("policy"), *((OmegaConf.select(cfg, "experiment.policies") or {}).values())]
        if not any(_is_lazy(node) for node in policies):
            target = str(OmegaConf.select(cfg, "policy._target_") or "?").rsplit(".", 1)[-1]
            fail("memory.path", value, f"null: no policy of this job uses a memory (policy is {target}; "
                 "a lazy policy such as policy=lazy_q does)")


def _check_speeds(cfg: DictConfig, key: str) -> None:
    node = OmegaConf.select(cfg, key)
    if node is None or node.get("allow_fast_targets", False):
        return
    robot, target = node.get("robot_max_speed"), node.get("target_max_speed")
    if isinstance(robot, (int, float)) and isinstance(target, (int, float)) and target > robot:
        fail(f"{key}.target_max_speed", target,
             f"<= {key}.robot_max_speed={robot} (targets slower than robots; set {key}.allow_fast_targets=true to lift)")
