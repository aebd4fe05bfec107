"""Validation of a composed config before any work: each value is checked by the object that owns it.

* A node with ``_target_`` (``sim``, ``policy``, ``matcher``, ``aggregator``, ``memory.policy``,
  every policy of ``experiment.policies``, ``baselines`` and ``variants``...) is checked by its
  class: a key that is not an argument of the class, or a value whose type is not the argument's
  annotation, is refused, then the class is built from the node (a lazy policy over a stand-in
  memory of the shape its job memory will have), and the constructor's ``ValueError``, whose
  message starts with the argument's name, becomes a config error naming the full key.
* The nodes without a class are dataclass schemas: :class:`Job` (the top-level options),
  :class:`MemoryOptions` (``memory`` and every ``...memories.<name>``) and the experiment
  runners' schemas (:mod:`lazyq_torch.config.runners`); a field declares its value's range.
* Across nodes and against the machine: the device, sizes whose tensors cannot fit in memory,
  memory files (readable, of this job's situation dimension, enough entries) and their use.

Every refusal is a :class:`ConfigError`, one line: ``<full key>=<value> is not allowed: <why>``.
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from lazyq_torch.config.job import check_device, check_memory_paths, check_sizes
from lazyq_torch.config.schema import (
    ANY,
    BOOL,
    INT0,
    INT1,
    INTS1,
    MEMORIES,
    MEMORY,
    NONNEG,
    POSITIVE,
    POSITIVES,
    PROB,
    STR,
    TARGET,
    TARGETS,
    Check,
    ConfigError,
    Found,
    Job,
    MemoryOptions,
    Partial,
    Schema,
    check_schema,
    fail,
    join_key,
    option,
    refuse,
    walk,
)
from lazyq_torch.config.targets import (
    arguments_of,
    build,
    check_arguments,
    check_lazy,
    locate,
    nested_targets,
    refuse_from,
)
from lazyq_torch.config import runners as _runner_schemas  # noqa: F401, E402 (fills RUNNER_SCHEMAS)


def validate(cfg: DictConfig) -> None:
    """Check every option of a composed config; raise :class:`ConfigError` on the first bad one."""
    for path, _, value in walk(cfg, ""):
        if value == "???" and not path.startswith("hydra."):
            fail(path, value, "set (it is mandatory)")
    found = Found()
    check_schema(Job, cfg, "", cfg, found)
    sim_base = cfg.get("sim")
    for path, node in found.targets:
        check_arguments(path, node)
    for path, changes in found.sim_changes:
        if isinstance(sim_base, DictConfig):
            check_arguments(path, OmegaConf.merge(OmegaConf.create({"_target_": sim_base._target_}), changes))
    check_device(cfg)
    check_sizes(cfg)
    lazy = []
    for path, node in [*found.targets, *(nested for target in found.targets for nested in nested_targets(*target))]:
        if str(node._target_).endswith("LazyQPolicy"):
            lazy.append((path, node))
        elif path == "sim":
            build(path, node, device="cpu")
        else:
            build(path, node)
    if isinstance(sim_base, DictConfig):
        for path, changes in found.sim_changes:
            merged = OmegaConf.merge(sim_base, changes)
            where = {str(k): join_key(path, k) for k in changes.keys()}
            values = arguments_of(merged)
            try:
                locate("sim", merged)(**values, device="cpu")
            except (ValueError, TypeError) as err:
                refuse_from("sim", values, err, where)
    check_memory_paths(cfg)
    for path, node in lazy:
        check_lazy(cfg, path, node)


__all__ = [
    "ANY",
    "BOOL",
    "INT0",
    "INT1",
    "INTS1",
    "MEMORIES",
    "MEMORY",
    "NONNEG",
    "POSITIVE",
    "POSITIVES",
    "PROB",
    "STR",
    "TARGET",
    "TARGETS",
    "Check",
    "ConfigError",
    "Job",
    "MemoryOptions",
    "Partial",
    "Schema",
    "check_arguments",
    "check_schema",
    "fail",
    "option",
    "refuse",
    "validate",
]
