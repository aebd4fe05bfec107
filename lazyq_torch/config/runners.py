"""The options of each experiment runner, as dataclass schemas (the structured config of ``experiment``).

A runner's node (``experiment.*``) has no class of its own to build it: its schema here declares
every option the runner reads and the range of each value; the app checks a composed config
against the schema of its ``experiment.runner`` before any work (:func:`lazyq_torch.config.validate`),
refusing an unknown key as well as a value out of range. Policies, memories and worlds inside an
experiment are checked by their own classes (``spec=TARGETS``, ``spec=MEMORIES``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from lazyq_torch.config.schema import (
    RUNNER_SCHEMAS,
    ANY,
    BOOL,
    INT0,
    INT1,
    INTS1,
    MEMORIES,
    NONNEG,
    POSITIVE,
    POSITIVES,
    PROB,
    STR,
    TARGETS,
    Check,
    Partial,
    Schema,
    check_target_range,
    fail,
    option,
)

_PARTS_BEYOND = ("fig9", "fig11")
_PARTS_FIDELITY = ("fig9", "fig3", "fig4", "fig11")


@dataclass
class _Experiment(Schema):
    name: str = option(STR)
    runner: str = option(STR)


@dataclass
class Compare(_Experiment):
    """``lazyq_torch.experiments.compare.run``: the selected policy next to ``policies``."""

    n_runs: int = option(INT1)
    n_steps: int = option(INT1)
    policies: Any = option(TARGETS)


@dataclass
class Trajectories(_Experiment):
    """``lazyq_torch.experiments.fig2.run`` (Figs. 2 and 10)."""

    figure: str = option(STR)
    n_steps: int = option(INT1)


@dataclass
class Fig3(_Experiment):
    memory_size: int = option(INT1)
    set_sizes: Any = option(INTS1)
    action_weight: float = option(NONNEG)

    @classmethod
    def entries(cls, exp: Any) -> Optional[tuple[int, str]]:
        return int(exp.memory_size), f"experiment.memory_size={exp.memory_size}"


@dataclass
class Fig4(_Experiment):
    memory_sizes: Any = option(INTS1)
    set_sizes: Any = option(INTS1)
    action_weight: float = option(NONNEG)

    @classmethod
    def entries(cls, exp: Any) -> Optional[tuple[int, str]]:
        return max(int(n) for n in exp.memory_sizes), "the largest of experiment.memory_sizes"


@dataclass
class Grid(_Experiment):
    """``fig6_8.run``: the baselines over robots x arena radius."""

    robots: Any = option(INTS1)
    radii: Any = option(POSITIVES)
    n_runs: int = option(INT1)
    n_steps: int = option(INT1)
    policies: Any = option(TARGETS)


@dataclass
class Fig9(_Experiment):
    memory_sizes: Any = option(INTS1)
    n_runs: int = option(INT1)
    n_runs_lazy: int = option(INT1)
    n_steps: int = option(INT1)
    policies: Any = option(TARGETS)

    @classmethod
    def entries(cls, exp: Any) -> Optional[tuple[int, str]]:
        return max(int(n) for n in exp.memory_sizes), "the largest of experiment.memory_sizes"


@dataclass
class Fig11(Grid):
    memories: Any = option(MEMORIES)


@dataclass
class TeamPart(Schema):
    """A Fig. 9-like part (of ``beyond`` and ``fidelity``): one team, its world, runs and steps."""

    n_robots: int = option(INT1)
    n_targets: int = option(INT0)
    arena_radius: float = option(POSITIVE)
    n_runs: int = option(INT1)
    n_steps: int = option(INT1)


@dataclass
class GridPart(Schema):
    """A Fig. 11-like part (of ``beyond`` and ``fidelity``): robots x radii with the memories."""

    robots: Any = option(INTS1)
    radii: Any = option(POSITIVES)
    n_runs: int = option(INT1)
    n_steps: int = option(INT1)
    n_targets: int = option(INT0)
    memories: Any = option(MEMORIES)


@dataclass
class BeyondFig9(TeamPart):
    memory_size: int = option(INT1)
    n_runs_baselines: int = option(INT1)


@dataclass
class BeyondFig11(GridPart):
    collective: Any = option(ANY)  # overrides of a variant's node: checked with the variant's class


@dataclass
class Beyond(_Experiment):
    parts: Any = option(Check("choice", choices=_PARTS_BEYOND, many=True))
    fig9: Any = option(BeyondFig9)
    fig11: Any = option(BeyondFig11)
    baselines: Any = option(TARGETS)
    variants: Any = option(TARGETS)

    @classmethod
    def entries(cls, exp: Any) -> Optional[tuple[int, str]]:
        if "fig9" not in [str(p) for p in exp.parts]:
            return None
        return int(exp.fig9.memory_size), f"experiment.fig9.memory_size={exp.fig9.memory_size}"


@dataclass
class FidelityChoices(Schema):
    """The paper's open choices of ``experiment=fidelity`` (and each reading's changes of them)."""

    explore_arena_radius: float = option(POSITIVE)
    explore_static_targets: bool = option(BOOL)
    n_targets_min: int = option(INT0)
    n_targets_max: int = option(INT0)
    max_rotation: float = option(PROB)
    n_candidates: int = option(INT1)
    set_size: int = option(INT1)
    action_weight: float = option(NONNEG)
    sensor_encoding: str = option(Check("choice", choices=("proximity", "distance", "distance_zero")))
    team_arena_radius: float = option(POSITIVE)
    target_speed_ratio: float = option(PROB)
    cog_approach: str = option(Check("choice", choices=("centroid", "full_speed")))
    cog_wander_p_change: float = option(PROB)
    acmommt_robot_weight: float = option(NONNEG)
    acmommt_shared_target_weight: float = option(PROB)

    @classmethod
    def relations(cls, node: Any, path: str, cfg: Any) -> None:
        check_target_range(node, path)


@dataclass
class FidelityFig9(TeamPart):
    memory_sizes: Any = option(INTS1)


@dataclass
class FidelityFig3(Schema):
    memory_size: int = option(INT1)
    n_memories: int = option(Check("int", low=2))
    set_sizes: Any = option(INTS1)
    positive_set_size: int = option(Check("int", low=2))


@dataclass
class FidelityFig4(Schema):
    readings: Any = option(ANY)  # "all" or keys of experiment.readings: checked by the runner's planned_parts
    memory_sizes: Any = option(INTS1)
    n_replicates: int = option(INT1)
    set_size: int = option(INT1)


@dataclass
class Fidelity(_Experiment):
    reading: str = option(STR)
    parts: Any = option(Check("choice", choices=_PARTS_FIDELITY, many=True))
    skip_unaffected: bool = option(BOOL)
    n_bootstrap: int = option(Check("int", low=100))
    choices: Any = option(FidelityChoices)
    readings: Any = option(Partial(FidelityChoices))
    fig9: Any = option(FidelityFig9)
    fig3: Any = option(FidelityFig3)
    fig4: Any = option(FidelityFig4)
    fig11: Any = option(GridPart)
    memories: Any = option(MEMORIES)
    policies: Any = option(TARGETS)

    @classmethod
    def relations(cls, node: Any, path: str, cfg: Any) -> None:
        readings = node.get("readings") or {}
        if str(node.get("reading")) not in readings:
            fail(f"{path}.reading", node.get("reading"), "one of " + ", ".join(map(str, readings.keys())))


SCHEMAS: dict[str, type[Schema]] = {
    "lazyq_torch.experiments.compare.run": Compare,
    "lazyq_torch.experiments.fig2.run": Trajectories,
    "lazyq_torch.experiments.fig3_4.run_fig3": Fig3,
    "lazyq_torch.experiments.fig3_4.run_fig4": Fig4,
    "lazyq_torch.experiments.fig6_8.run": Grid,
    "lazyq_torch.experiments.fig9.run": Fig9,
    "lazyq_torch.experiments.fig11.run": Fig11,
    "lazyq_torch.experiments.beyond.run": Beyond,
    "lazyq_torch.experiments.fidelity.run": Fidelity,
}
"""The schema of each runner's ``experiment`` node (a runner not listed here is not checked)."""

RUNNER_SCHEMAS.update(SCHEMAS)
