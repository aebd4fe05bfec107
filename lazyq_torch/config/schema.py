"""Config errors, value ranges and the dataclass schemas of the nodes without a class of their own."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, Iterator, Optional

from omegaconf import DictConfig, ListConfig, OmegaConf


class ConfigError(ValueError):
    """A config value outside its allowed range; the message is one line naming key and range."""


def refuse(key: str, value: Any, reason: str) -> None:
    raise ConfigError(" ".join(f"{key}={value!r} is not allowed: {reason}".split()))


def fail(key: str, value: Any, allowed: str) -> None:
    refuse(key, value, f"must be {allowed}")


# ---------------------------------------------------------------------------------- value ranges
@dataclass(frozen=True)
class Check:
    """The range of one option of a schema (``many``: a list of such values, or one value)."""

    kind: str  # "int", "float", "bool", "choice", "str", "path"
    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = False
    high_open: bool = False
    nullable: bool = False
    choices: tuple = ()
    many: bool = False
    note: str = ""

    def describe(self) -> str:
        if self.kind == "choice":
            text = "one of " + ", ".join(map(str, self.choices))
        elif self.kind == "bool":
            text = "true or false"
        elif self.kind in ("str", "path"):
            text = "a string" if self.kind == "str" else "null or the path of a lazy memory file (.safetensors)"
        else:
            number = (lambda v: str(int(v))) if self.kind == "int" else (lambda v: f"{v:g}")
            lo = "-inf" if self.low is None else number(self.low)
            hi = "inf" if self.high is None else number(self.high)
            left = "(" if self.low_open or self.low is None else "["
            right = ")" if self.high_open or self.high is None else "]"
            text = ("an integer in " if self.kind == "int" else "a number in ") + f"{left}{lo}, {hi}{right}"
        text += " or null" if self.nullable and self.kind != "path" else ""
        return text + (f" ({self.note})" if self.note else "")

    def accepts(self, value: Any) -> bool:
        if value is None:
            return self.nullable
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "choice":
            return any(value == c and isinstance(value, bool) == isinstance(c, bool) for c in self.choices)
        if self.kind in ("str", "path"):
            return isinstance(value, str)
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


INT0, INT1 = Check("int", low=0), Check("int", low=1)
INTS1 = Check("int", low=1, many=True)
POSITIVE, NONNEG = Check("float", low=0, low_open=True), Check("float", low=0)
POSITIVES = Check("float", low=0, low_open=True, many=True)
PROB = Check("float", low=0, high=1)
BOOL, STR = Check("bool"), Check("str")


class _Spec:
    """What a schema field holds when it is not one value: a node checked by others."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


ANY = _Spec("ANY")  # not checked here (its owner checks it where it is used)
TARGET = _Spec("TARGET")  # a node with _target_: checked by its class
TARGETS = _Spec("TARGETS")  # a mapping name -> node with _target_
MEMORY = _Spec("MEMORY")  # a MemoryOptions node
MEMORIES = _Spec("MEMORIES")  # a mapping name -> MemoryOptions node
EXPERIMENT = _Spec("EXPERIMENT")  # the schema of experiment.runner
SIM_CHANGES = _Spec("SIM_CHANGES")  # some arguments of the sim node's class, merged over it


@dataclass(frozen=True)
class Partial:
    """A mapping name -> a node of some of ``schema``'s options (e.g. the fidelity readings)."""

    schema: type


RUNNER_SCHEMAS: dict[str, type] = {}
"""The schema of each experiment runner's ``experiment`` node, by runner (filled by
:mod:`lazyq_torch.config.runners`, which :mod:`lazyq_torch.config` imports)."""


def option(spec: Any = ANY) -> Any:
    """A schema field: ``spec`` is a :class:`Check`, a schema class, :class:`Partial` or a node kind."""
    return dataclasses.field(default=None, metadata={"spec": spec})


class Schema:
    """A config node without a class of its own: a dataclass whose fields are its options."""

    @classmethod
    def relations(cls, node: Any, path: str, cfg: DictConfig) -> None:
        """Checks between this node's values (after each value's own check)."""

    @classmethod
    def entries(cls, exp: Any) -> Optional[tuple[int, str]]:
        """(entries, why) a job's ``memory`` must hold, or None (any non-empty memory)."""
        return None


def _n_threads_check() -> Check:
    """torch/FAISS threads: at most the machine's logical CPUs (``os.cpu_count()``); a larger
    number only oversubscribes, and 100,000 threads cannot be started."""
    cpus = os.cpu_count() or 1
    return Check("int", low=1, high=cpus, nullable=True, note=f"at most the {cpus} CPUs of this machine")


@dataclass
class Job(Schema):
    """The top-level options (``conf/config.yaml``) and the groups."""

    # Seeds are 32-bit (the counter-based draws take seed mod 2**32): larger ones would repeat smaller ones.
    seed: int = option(Check("int", low=0, high=2**32, high_open=True))
    device: str = option(STR)
    n_threads: Optional[int] = option(_n_threads_check())
    progress: Any = option(Check("choice", choices=("auto", True, False)))
    tensorboard: bool = option(BOOL)
    derive_seed: bool = option(BOOL)
    sim: Any = option(TARGET)
    matcher: Any = option(TARGET)
    aggregator: Any = option(TARGET)
    policy: Any = option(TARGET)
    memory: Any = option(MEMORY)
    experiment: Any = option(EXPERIMENT)
    hydra: Any = option(ANY)


@dataclass
class MemoryOptions(Schema):
    """A lazy memory: loaded from ``path``, or explored by ``policy`` in ``sim`` for ``n_steps``."""

    path: Optional[str] = option(Check("path", nullable=True))
    save: bool = option(BOOL)
    n_steps: int = option(INT1)
    n_targets_min: int = option(INT0)
    n_targets_max: int = option(INT0)
    policy: Any = option(TARGET)
    sim: Any = option(SIM_CHANGES)

    @classmethod
    def relations(cls, node: Any, path: str, cfg: DictConfig) -> None:
        check_target_range(node, path)


def check_target_range(node: Any, path: str) -> None:
    """A one-line config error unless the node's ``n_targets_min <= n_targets_max`` (when both are integers)."""
    low, high = node.get("n_targets_min"), node.get("n_targets_max")
    if isinstance(low, int) and isinstance(high, int) and low > high:
        fail(f"{path}.n_targets_min", low, f"<= {path}.n_targets_max={high}")


# ---------------------------------------------------------------------------------- walking the tree
def join_key(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


def value_of(node: DictConfig, key: Any) -> Any:
    return "???" if OmegaConf.is_missing(node, key) else node[key]


def walk(node: Any, path: str) -> Iterator[tuple[str, str, Any]]:
    """(dotted path, key name, value) of every leaf, list elements included."""
    if isinstance(node, DictConfig):
        for key in node.keys():
            if str(key).startswith("_"):
                continue
            value, sub = value_of(node, key), join_key(path, key)
            if isinstance(value, DictConfig):
                yield from walk(value, sub)
            elif isinstance(value, (ListConfig, list, tuple)):  # resolvers may return plain lists
                yield from walk_list(value, sub, str(key))
            else:
                yield sub, str(key), value


def walk_list(node: Any, path: str, name: str) -> Iterator[tuple[str, str, Any]]:
    for i, value in enumerate(node):
        if isinstance(value, DictConfig):
            yield from walk(value, f"{path}[{i}]")
        elif isinstance(value, (ListConfig, list, tuple)):
            yield from walk_list(value, f"{path}[{i}]", name)
        else:
            yield f"{path}[{i}]", name, value


@dataclass
class Found:
    """The nodes a schema walk hands to their owners: classes to build, memories to inspect."""

    targets: list = dataclasses.field(default_factory=list)  # (path, node)
    memories: list = dataclasses.field(default_factory=list)  # (path, node)
    sim_changes: list = dataclasses.field(default_factory=list)  # (path, node)


def check_schema(schema: type, node: Any, path: str, cfg: DictConfig, found: Found, partial: bool = False) -> None:
    """Check ``node`` against a schema dataclass: unknown keys, each value's range, then the relations."""
    if not isinstance(node, DictConfig):
        fail(path, node, "a mapping of options")
    fields = {f.name: f.metadata.get("spec", ANY) for f in dataclasses.fields(schema)}
    for key in node.keys():
        if not str(key).startswith("_") and str(key) not in fields:
            refuse(
                join_key(path, key),
                value_of(node, key),
                f"{path or 'the config'} has no such option (its options: {', '.join(fields)})",
            )
    for name, spec in fields.items():
        if name in node:
            _check_spec(spec, value_of(node, name), join_key(path, name), cfg, found)
    if not partial:
        schema.relations(node, path, cfg)


def _check_spec(spec: Any, value: Any, path: str, cfg: DictConfig, found: Found) -> None:
    if value == "???":
        fail(path, value, "set (it is mandatory)")
    if isinstance(spec, Check):
        if spec.many and isinstance(value, (ListConfig, list, tuple)):
            if not len(value):
                fail(path, [], "a non-empty list of " + spec.describe())
            for i, item in enumerate(value):
                if not spec.accepts(item):
                    fail(f"{path}[{i}]", item, spec.describe())
        elif not spec.accepts(value):
            fail(path, value, spec.describe() + (", or a list of them" if spec.many else ""))
    elif isinstance(spec, type) and issubclass(spec, Schema):
        check_schema(spec, value, path, cfg, found)
    elif isinstance(spec, Partial):
        if not isinstance(value, DictConfig):
            fail(path, value, f"a mapping of names to options of {spec.schema.__name__}")
        for name in value.keys():
            entry = value_of(value, name)
            if entry is not None:
                check_schema(spec.schema, entry, join_key(path, name), cfg, found, partial=True)
    elif spec is TARGET:
        if value is not None:
            _target_node(value, path)
            found.targets.append((path, value))
    elif spec in (TARGETS, MEMORIES):
        if value is None:
            return
        if not isinstance(value, DictConfig):
            fail(path, value, "a mapping of names to nodes")
        for name in value.keys():
            _check_spec(TARGET if spec is TARGETS else MEMORY, value_of(value, name), join_key(path, name), cfg, found)
    elif spec is MEMORY:
        if value is not None:
            check_schema(MemoryOptions, value, path, cfg, found)
            found.memories.append((path, value))
    elif spec is SIM_CHANGES:
        if value is not None:
            found.sim_changes.append((path, value))
    elif spec is EXPERIMENT:
        schema = RUNNER_SCHEMAS.get(str(value.get("runner", ""))) if isinstance(value, DictConfig) else None
        if schema is not None:
            check_schema(schema, value, path, cfg, found)


def _target_node(node: Any, path: str) -> None:
    if not isinstance(node, DictConfig) or "_target_" not in node:
        fail(path, node, "a node with a _target_ (a class and its arguments)")
