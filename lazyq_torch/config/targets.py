"""The nodes with a ``_target_``, checked by their class: arguments, types, then the class built."""

from __future__ import annotations

import inspect
import math
import re
import typing
import warnings
from typing import Any, Iterator, Optional

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from lazyq_torch.config.job import resolve_path
from lazyq_torch.config.schema import ConfigError, join_key, value_of, fail, refuse


def locate(path: str, node: DictConfig) -> Any:
    from hydra.utils import get_object

    try:
        return get_object(str(node._target_))
    except Exception as err:  # Hydra's ImportError/ValueError variants
        refuse(f"{path}._target_", str(node._target_), f"the name of a class or function ({type(err).__name__})")


def _parameters(obj: Any) -> tuple[Optional[set], dict]:
    """(argument names or None for **kwargs, resolved type hints) of a class or function."""
    function = obj.__init__ if inspect.isclass(obj) else obj
    try:
        signature = inspect.signature(obj)
    except (TypeError, ValueError):
        return None, {}
    try:
        hints = typing.get_type_hints(function)
    except Exception:  # an annotation that does not resolve: no type check
        hints = {}
    if any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values()):
        return None, hints
    return {name for name, p in signature.parameters.items() if p.kind is not p.VAR_POSITIONAL}, hints


def _type_ok(hint: Any, value: Any) -> bool:
    """Whether a config value (None, bool, int, float, str, a node) can be an argument of this type."""
    origin = typing.get_origin(hint)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        return any(_type_ok(arg, value) for arg in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return (
            not isinstance(value, bool)
            and isinstance(value, (int, float))
            and math.isfinite(value)
            and int(value) == value
        )
    if hint is float:
        return not isinstance(value, bool) and isinstance(value, (int, float))
    if hint is str:
        return isinstance(value, str)
    if typing.get_origin(hint) is typing.Literal:
        return value in typing.get_args(hint)
    return True  # tensors, sequences, callables, classes: their constructor checks them


def _hint_name(hint: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null"}
    if typing.get_origin(hint) is typing.Union or str(typing.get_origin(hint)) == "<class 'types.UnionType'>":
        return " or ".join(dict.fromkeys(_hint_name(arg) for arg in typing.get_args(hint)))
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def check_arguments(path: str, node: DictConfig) -> None:
    """A ``_target_`` node's keys are arguments of its class, each of the annotated type."""
    obj = locate(path, node)
    names, hints = _parameters(obj)
    for key in node.keys():
        key = str(key)
        if key.startswith("_"):
            continue
        value, sub = value_of(node, key), join_key(path, key)
        if value == "???":
            fail(sub, value, "set (it is mandatory)")
        if names is not None and key not in names:
            refuse(
                sub,
                value,
                f"{node._target_} has no argument {key} (its arguments: {', '.join(sorted(names - {'self'}))})",
            )
        if isinstance(value, DictConfig) and "_target_" in value:
            check_arguments(sub, value)
        elif key in hints and not isinstance(value, (DictConfig, ListConfig)) and not _type_ok(hints[key], value):
            fail(sub, value, _hint_name(hints[key]))


def nested_targets(path: str, node: DictConfig) -> Iterator[tuple[str, DictConfig]]:
    """The ``_target_`` nodes inside the arguments of a ``_target_`` node (e.g. a situation transform)."""
    for key in node.keys():
        value = value_of(node, key)
        if isinstance(value, DictConfig) and "_target_" in value:
            yield join_key(path, key), value
            yield from nested_targets(join_key(path, key), value)


def arguments_of(node: DictConfig) -> dict:
    return {str(k): v for k, v in OmegaConf.to_container(node, resolve=True).items() if not str(k).startswith("_")}


def refuse_from(path: str, values: dict, err: Exception, where: Optional[dict] = None, suffix: str = "") -> None:
    """Turn a constructor's error (its message starts with the argument's name) into a config error."""
    message = " ".join(str(err).split())
    match = re.match(r"([A-Za-z_]\w*)", message)
    if match and match.group(1) in values:
        name = match.group(1)
        reason = re.sub(r"^=\S*", "", message[match.end() :]).strip(" :,")
        key = (where or {}).get(name, join_key(path, name))
        refuse(key, values[name], reason + suffix)
    raise ConfigError(f"{path}: {message}{suffix}")


def build(path: str, node: DictConfig, **extra: Any) -> Any:
    """Build a ``_target_`` node (a ``_partial_`` one is called), as a check: its errors name the key."""
    obj = locate(path, node)
    values = arguments_of(node)
    values = {k: v for k, v in values.items() if not (isinstance(v, dict) and "_target_" in v)}
    try:
        return obj(**values, **extra)
    except (ValueError, TypeError) as err:
        refuse_from(path, values, err)


def _memory_of(cfg: DictConfig, path: str) -> tuple[str, Optional[DictConfig]]:
    """The memory node a lazy policy node decides over: ``experiment.memories.<name>`` for
    ``experiment.policies.<name>`` when there is one, else ``memory``."""
    head, _, name = path.rpartition(".")
    if head.endswith(".policies"):
        own = OmegaConf.select(cfg, f"{head[: -len('.policies')]}.memories.{name}")
        if isinstance(own, DictConfig):
            return f"{head[: -len('.policies')]}.memories.{name}", own
    return "memory", cfg.get("memory")


def _shape_of(cfg: DictConfig, path: str, node: Optional[DictConfig]) -> tuple[int, int, bool, str]:
    """(entries N, situation dimension D, counts, where from) of the memory a node will give."""
    if node is not None and node.get("path"):
        from lazyq_torch.memory import inspect_file

        info = inspect_file(resolve_path(node.path))
        return (
            int(info["n_entries"]),
            int(info["situation_dim"]),
            bool(info["counts"]),
            f"{path}.path={node.path!r} (N={info['n_entries']}, D={info['situation_dim']}, "
            f"counts: {'yes' if info['counts'] else 'no'})",
        )
    sim = OmegaConf.merge(cfg.sim, node.get("sim") or {}) if node is not None else cfg.sim
    steps = int(node.get("n_steps", 1)) if node is not None else 1
    return steps * int(sim.get("n_envs", 1)) * int(sim.get("n_robots", 1)), 2 * int(sim.get("n_sectors", 16)), True, ""


PROBE_ENTRIES = 64
"""Entries of the stand-in memory a lazy policy node is built over before any work (at most)."""


def check_lazy(cfg: DictConfig, path: str, node: DictConfig) -> None:
    """Build a lazy policy node over a stand-in memory of its job memory's shape (random values)."""
    memory_path, memory_node = _memory_of(cfg, path)
    n, dim, counts, source = _shape_of(cfg, memory_path, memory_node)
    world_dim = 2 * int(OmegaConf.select(cfg, "sim.n_sectors") or 16)
    values = arguments_of(node)
    situation_dim = values.get("situation_dim")
    if source and situation_dim is None and dim != world_dim:
        fail(
            f"{memory_path}.path",
            memory_node.path,
            f"a memory of this job's situation dimension {world_dim} (2 x sim.n_sectors); this file's is {dim}",
        )
    from lazyq_torch.memory import LazyMemory

    size = max(1, min(n, PROBE_ENTRIES))
    generator = torch.Generator().manual_seed(0)
    situations = torch.rand(size, dim, generator=generator)
    probe = LazyMemory(
        situations=situations,
        actions=torch.rand(size, 2, generator=generator) * torch.tensor([2.0, 1.0]) - torch.tensor([1.0, 0.0]),
        next_situations=situations.roll(1, 0),
        utilities=torch.randint(-1, 2, (size,), generator=generator),
        counts=torch.randint(0, 5, (size,), generator=generator) if counts else None,
    )
    values.pop("situation_transform", None)  # its own node, checked by its class
    if "aggregator" not in values:  # the job's aggregator group, unless the node has its own (as the app builds it)
        aggregator = cfg.get("aggregator")
        values["aggregator"] = build("aggregator", aggregator) if aggregator is not None else "min"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # K or k larger than a small stand-in memory: clamped
            locate(path, node)(memory=probe, matcher="cdist", seed=0, **values)
    except (ValueError, TypeError) as err:
        refuse_from(path, values, err, suffix=f" (the memory: {source})" if source else "")
    if isinstance(situation_dim, int) and situation_dim > world_dim:
        fail(
            f"{path}.situation_dim",
            situation_dim,
            f"at most this job's situation dimension {world_dim} (2 x sim.n_sectors)",
        )
