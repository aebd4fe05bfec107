"""The claims that ``experiment=fidelity`` measures (docs/fidelity.md).

:data:`CLAIMS` lists every claim of the README's "What reproduces" table as a quantity whose
sign (or zero) the paper asserts, with the part of the experiment that measures it
(:data:`PARTS`) and the open choices each part uses (:data:`PART_CHOICES`). :func:`measurement`
makes a claim's row of ``claims.csv``: its value, 95% interval and verdict under one reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lazyq_torch.stats import verdict

PARTS = ("fig9", "fig3", "fig4", "fig11")

#: The choices each part uses: a reading that changes none of them leaves the part's claims as
#: they are in ``base`` (``experiment.skip_unaffected``).
#: The choices of the world's speeds and of the Fig. 9 baselines.
WORLD_CHOICES = {"target_speed_ratio"}
BASELINE_CHOICES = {"cog_approach", "cog_wander_p_change", "acmommt_robot_weight", "acmommt_shared_target_weight"}
#: The choices the ``awareness`` claim (A-CMOMMT - center-of-gravity) uses: no memory or rule enters it.
AWARENESS_CHOICES = WORLD_CHOICES | BASELINE_CHOICES

PART_CHOICES = {
    "fig9": {
        "explore_arena_radius",
        "explore_static_targets",
        "n_targets_min",
        "n_targets_max",
        "max_rotation",
        "n_candidates",
        "set_size",
        "action_weight",
        "sensor_encoding",
    }
    | WORLD_CHOICES
    | BASELINE_CHOICES,
    "fig3": {
        "explore_arena_radius",
        "explore_static_targets",
        "n_targets_min",
        "n_targets_max",
        "max_rotation",
        "action_weight",
        "sensor_encoding",
    },
    "fig11": {"team_arena_radius", "max_rotation", "n_candidates", "set_size", "action_weight", "sensor_encoding"}
    | WORLD_CHOICES,
}
PART_CHOICES["fig4"] = PART_CHOICES["fig3"]
#: The choices a part uses only under some readings: the target speed enters the single-robot
#: explorations of Fig. 3 / Fig. 4 only when their targets move (``explore_static_targets`` false).
MOVING_TARGET_CHOICES = {"fig3": WORLD_CHOICES, "fig4": WORLD_CHOICES}


def part_choices(part: str, choices: dict) -> set[str]:
    """The choices that ``part`` uses under ``choices`` (:data:`PART_CHOICES`, and the target speed
    where the part's explorations move their targets)."""
    uses = set(PART_CHOICES[part])
    if part in MOVING_TARGET_CHOICES and not choices.get("explore_static_targets", True):
        uses |= MOVING_TARGET_CHOICES[part]
    return uses


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, as a quantity whose sign (or zero) the paper asserts.

    Attributes:
        name: identifier (a column of the tables, the figure's file name).
        figure: the paper's figure.
        part: the part of the experiment that measures it.
        direction: what the paper says of the quantity: ``greater`` (> 0), ``less`` (< 0) or
            ``equal`` (= 0).
        quantity: what is measured, in words.
        paper: the paper's own words.
    """

    name: str
    figure: str
    part: str
    direction: str
    quantity: str
    paper: str


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "lazy_vs_random",
        "Fig. 9",
        "fig9",
        "greater",
        "lazy Q (largest memory) - random, paired worlds",
        "there is an important performance gain associated with the lazy Q-learning over a purely random "
        "selection policy",
    ),
    Claim(
        "lazy_vs_center_of_gravity",
        "Fig. 9",
        "fig9",
        "greater",
        "lazy Q (largest memory) - center-of-gravity, paired worlds",
        "lazy Q-learning performs better than the user-defined non-cooperative policy",
    ),
    Claim(
        "acmommt_vs_lazy",
        "Fig. 9",
        "fig9",
        "greater",
        "A-CMOMMT - lazy Q (largest memory), paired worlds",
        "the lazy Q-learned behavior performance cannot reach the level of the A-CMOMMT performance",
    ),
    Claim(
        "memory_size_mean",
        "Fig. 9",
        "fig9",
        "greater",
        "lazy Q: largest - smallest memory (prefixes of one exploration per run), paired",
        "As to decide what memory size fits better for a given application, we are only able to point out "
        "that the larger the better",
    ),
    Claim(
        "memory_size_spread",
        "Fig. 9",
        "fig9",
        "less",
        "std of lazy Q over runs: largest - smallest memory (paired bootstrap)",
        "a larger size of the lazy memory implies a smaller standard deviation",
    ),
    Claim(
        "awareness",
        "Fig. 8",
        "fig9",
        "greater",
        "A-CMOMMT - center-of-gravity on the Fig. 9 setting, paired (a spot check of Fig. 8; no choice of the "
        "memory or of the rule enters it)",
        "taking into account the other robots improves the overall performance of the team",
    ),
    Claim(
        "null_region",
        "Fig. 3",
        "fig3",
        "greater",
        "null sets at k = 10: memory - incoherent (over memories)",
        "null rewards lead to null rewards in similar situations",
    ),
    Claim(
        "negative_region",
        "Fig. 3",
        "fig3",
        "less",
        "negative sets at k = 10: memory - incoherent (over memories)",
        "negative rewards tend to be associated with similar situations",
    ),
    Claim(
        "positives_incoherent",
        "Fig. 3",
        "fig3",
        "equal",
        "positive sets at k = positive_set_size: memory - incoherent (over memories)",
        "the measured values ... are identical to the incoherent memory ones for the positive rewards",
    ),
    Claim(
        "gain_with_k",
        "Fig. 4",
        "fig3",
        "greater",
        "null gain (memory - incoherent) at k = 10 minus at k = 2 (over memories)",
        "gain is directly proportional ... to the size of the set of similar situations",
    ),
    Claim(
        "null_gain_with_size",
        "Fig. 4",
        "fig4",
        "greater",
        "slope of the null gain at k = set_size per tenfold memory size (independent explorations)",
        "gain is directly proportional to the size of the memory",
    ),
    Claim(
        "negative_gain_with_size",
        "Fig. 4",
        "fig4",
        "less",
        "slope of the negative gain (memory - incoherent, < 0) at k = set_size per tenfold memory size",
        "gain is directly proportional to the size of the memory ... (c) Negative rewards are less numerous",
    ),
    Claim("p_positive", "Sec. 4", "fig3", "equal", "p+ of a 10,000-entry memory - the paper's 0.210", "r+(1) = 0.210"),
    Claim("p_null", "Sec. 4", "fig3", "equal", "p0 of a 10,000-entry memory - the paper's 0.578", "r0(1) = 0.578"),
    Claim("p_negative", "Sec. 4", "fig3", "equal", "p- of a 10,000-entry memory - the paper's 0.212", "r-(1) = 0.212"),
    Claim(
        "cooperative_vs_collective",
        "Fig. 11",
        "fig11",
        "greater",
        "cooperative (32-d, pessimistic) - collective (16-d) lazy Q, mean over the grid, paired worlds",
        "the results show that this algorithm accounts for increased performance of the group of robots vs. "
        "a non-cooperative group",
    ),
)
CLAIMS_BY_NAME = {claim.name: claim for claim in CLAIMS}
#: Claims that no choice of the memory or of the rule enters: measured in the ``base`` job and in
#: the readings that change one of the choices they use (:data:`AWARENESS_CHOICES`).
READING_INDEPENDENT = frozenset({"awareness"})


def measurement(claim: str, reading: str, value: float, low: float, high: float, n: int, **detail: Any) -> dict:
    """One row of ``claims.csv``: the claim's value, interval and verdict under one reading."""
    spec = CLAIMS_BY_NAME[claim]
    return {
        "claim": claim,
        "figure": spec.figure,
        "reading": reading,
        "value": float(value),
        "low": float(low),
        "high": float(high),
        "n": int(n),
        "direction": spec.direction,
        "verdict": verdict(float(low), float(high), spec.direction),
        "detail": "; ".join(f"{k}={_short(v)}" for k, v in detail.items()),
    }


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)
