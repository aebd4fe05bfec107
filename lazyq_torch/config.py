"""Validation of a composed config before any work (a bad value names its key and the allowed range).

Rules are keyed by the option's name, wherever it appears in the tree (``sim.arena_radius``,
``experiment.memory.sim.arena_radius``, a policy inside ``experiment.policies``...), so a new
config file is checked without registering it. Cross-field rules follow.
"""

from __future__ import annotations

import math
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
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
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
    "seed": Rule("int", low=0),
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
    "secondary": Rule("choice", choices=("nearest", "mean")),
    "baseline": Rule("choice", choices=("none", "situation")),
    "baseline_size": Rule("int", low=1),
    "aggregation": Rule("choice", choices=("min", "mean", "max"), nullable=True),
    "set_size_rule": Rule("choice", choices=("fixed", "coherence")),
    "coherence_set_sizes": Rule("int", low=1),
    "ring_smoothing": Rule("float", low=0),
    "n_runs_baselines": Rule("int", low=1),
    "memory_size": Rule("int", low=1),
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
    except (RuntimeError, TypeError):
        fail("device", device, "a torch device such as cpu, cuda or cuda:0")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        fail("device", device, "cpu on this machine (no CUDA device is available)")


def _check_speeds(cfg: DictConfig, key: str) -> None:
    node = OmegaConf.select(cfg, key)
    if node is None or node.get("allow_fast_targets", False):
        return
    robot, target = node.get("robot_max_speed"), node.get("target_max_speed")
    if isinstance(robot, (int, float)) and isinstance(target, (int, float)) and target > robot:
        fail(f"{key}.target_max_speed", target,
             f"<= {key}.robot_max_speed={robot} (targets slower than robots; set {key}.allow_fast_targets=true to lift)")
