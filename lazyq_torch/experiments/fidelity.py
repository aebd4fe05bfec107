"""A reproduction map of the paper's open choices (docs/fidelity.md): the ``experiment=fidelity`` entry.

One job measures one *reading* of the paper: a value for every choice the paper leaves open
(``experiment.choices``: exploration arena, static or moving targets while exploring, number of
exploration targets, the random policy's rotation range, K, k, the action weight, the sensor
encoding, the Fig. 11 team arena), changed by the reading's entry of ``experiment.readings``.
For that reading it measures every claim of the README's "What reproduces" table with a 95%
interval and a verdict, in the parts the reading affects. The work is split by concern:

- :mod:`lazyq_torch.experiments.fidelity_claims`: the claims (:data:`CLAIMS`) and their rows;
- :mod:`lazyq_torch.experiments.fidelity_parts`: the four parts (Fig. 9, Fig. 3, Fig. 4,
  Fig. 11) and the config nodes a reading gives them;
- :mod:`lazyq_torch.stats`: the intervals and the verdict (:func:`verdict`);
- :mod:`lazyq_torch.experiments.fidelity_report`: the gathered table, ``summary.md`` and plots;
- this module: the reading of a job's config (:func:`reading_choices`, :func:`planned_parts`),
  the runner (:func:`run`), the Hydra callback (:class:`GatherTable`) and the command line.

A job writes ``claims.csv`` (one row per claim), ``reading.json`` (the reading's choices and
which parts ran), the tidy tables of each part and ``memories.csv``. :func:`gather` turns the
jobs of a sweep into ``results.csv``, ``summary.md``, ``fidelity_map.png`` and one
``claim_<name>.png`` per claim; the multirun's end calls it (:class:`GatherTable`), and so does
``python -m lazyq_torch.experiments.fidelity SWEEP_DIR [OUT_DIR]``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Optional

from omegaconf import DictConfig, OmegaConf

from lazyq_torch.config import fail
from lazyq_torch.experiments.common import Context, format_table, write_csv
from lazyq_torch.files import write_text
from lazyq_torch.experiments.fidelity_claims import (
    CLAIMS,
    CLAIMS_BY_NAME,
    PART_CHOICES,
    PARTS,
    READING_INDEPENDENT,
    Claim,
    measurement,
    part_choices,
)
from lazyq_torch.experiments.fidelity_parts import (
    PART_RUNNERS,
    EncodedPolicy,
    baseline_node,
    encode_memory,
    encoded_lazy_policy,
    explore_batch,
    lazy_node,
    part_fig3,
    part_fig4,
    part_fig9,
    part_fig11,
    single_robot_node,
    target_speed,
)
from lazyq_torch.experiments.fidelity_report import (
    cell,
    claim_figure,
    gather,
    load_jobs,
    map_figure,
    summary_markdown,
    table,
)
from lazyq_torch.stats import (
    DIRECTIONS,
    VERDICTS,
    bootstrap_std_difference,
    slope_interval,
    t_interval,
    verdict,
)

__all__ = [
    "CLAIMS",
    "CLAIMS_BY_NAME",
    "DIRECTIONS",
    "PARTS",
    "PART_CHOICES",
    "PART_RUNNERS",
    "READING_INDEPENDENT",
    "VERDICTS",
    "Claim",
    "EncodedPolicy",
    "GatherTable",
    "baseline_node",
    "bootstrap_std_difference",
    "cell",
    "check_configured",
    "claim_figure",
    "part_choices",
    "target_speed",
    "encode_memory",
    "encoded_lazy_policy",
    "explore_batch",
    "gather",
    "lazy_node",
    "load_jobs",
    "main",
    "map_figure",
    "measurement",
    "part_fig3",
    "part_fig4",
    "part_fig9",
    "part_fig11",
    "planned_parts",
    "reading_choices",
    "run",
    "single_robot_node",
    "slope_interval",
    "summary_markdown",
    "t_interval",
    "table",
    "verdict",
]


#: The allowed values of the choices of the world and of the baselines: (test, the allowed range).
CHOICE_RULES = {
    "target_speed_ratio": (
        lambda v: _number(v) and 0.0 <= v <= 1.0,
        "a number in [0, 1] (targets no faster than the robots: paper section 3)",
    ),
    "cog_approach": (lambda v: v in ("centroid", "full_speed"), "one of centroid, full_speed"),
    "cog_wander_p_change": (lambda v: _number(v) and 0.0 <= v <= 1.0, "a probability in [0, 1]"),
    "acmommt_robot_weight": (lambda v: _number(v) and 0.0 <= v < math.inf, "a number >= 0"),
    "acmommt_shared_target_weight": (lambda v: _number(v) and 0.0 <= v <= 1.0, "a number in [0, 1]"),
}


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def reading_choices(exp: DictConfig) -> tuple[dict, dict]:
    """(base choices, this job's choices): ``experiment.choices``, then the reading's changes."""
    readings = exp.readings
    name = str(exp.reading)
    if name not in readings:
        fail("experiment.reading", name, "one of " + ", ".join(map(str, readings.keys())))
    base = OmegaConf.to_container(exp.choices, resolve=True)
    for reading, changes in readings.items():
        unknown = set(changes or {}) - set(base)
        if unknown:
            fail(
                f"experiment.readings.{reading}", sorted(unknown)[0], "a key of experiment.choices: " + ", ".join(base)
            )
    for key, (test, allowed) in CHOICE_RULES.items():
        if key in base and not test(base[key]):
            fail(f"experiment.choices.{key}", base[key], allowed)
        for reading, changes in readings.items():
            if changes and key in changes and not test(changes[key]):
                fail(f"experiment.readings.{reading}.{key}", changes[key], allowed)
    changes = readings[name]
    choices = {**base, **(OmegaConf.to_container(changes, resolve=True) if changes is not None else {})}
    return base, choices


def check_configured(ctx: Context, base: dict) -> None:
    """Refuse a config whose world or baselines disagree with ``experiment.choices``.

    experiment=fidelity sets the target speed and the baselines' options from the choices (the
    base reading = the configured world and policies, so that every reading is a change of one
    choice from them); a different ``sim.target_max_speed`` or baseline option set directly
    would be replaced silently: it is refused with the choice to set instead.
    """
    speed = target_speed(ctx, base)
    configured = float(OmegaConf.select(ctx.cfg, "sim.target_max_speed", default=speed))
    if configured != speed:
        fail(
            "sim.target_max_speed",
            configured,
            f"experiment.choices.target_speed_ratio x sim.robot_max_speed = "
            f"{speed} with experiment=fidelity (set experiment.choices.target_speed_ratio instead)",
        )
    for name, key, choice, default in (
        ("center_of_gravity", "approach", "cog_approach", "centroid"),
        ("center_of_gravity", "wander_p_change", "cog_wander_p_change", 0.05),
        ("acmommt", "robot_weight", "acmommt_robot_weight", 1.0),
        ("acmommt", "shared_target_weight", "acmommt_shared_target_weight", 0.1),
    ):
        node = ctx.exp.policies[name]
        value = node[key] if key in node else default
        if value != base[choice]:
            fail(
                f"experiment.policies.{name}.{key}",
                value,
                f"experiment.choices.{choice} = {base[choice]!r} with "
                f"experiment=fidelity (set experiment.choices.{choice} instead)",
            )


def planned_parts(exp: DictConfig, base: dict, choices: dict) -> tuple[list[str], dict[str, str]]:
    """(parts to run, {skipped part: why}) for this job."""
    parts = [str(p) for p in exp.parts]
    for part in parts:
        if part not in PARTS:
            fail("experiment.parts", part, "a list of " + ", ".join(PARTS))
    fig4_readings = exp.fig4.readings
    if isinstance(fig4_readings, str):
        if fig4_readings != "all":
            fail("experiment.fig4.readings", fig4_readings, '"all" or a list of keys of experiment.readings')
    else:
        for name in fig4_readings:
            if name not in exp.readings:
                fail("experiment.fig4.readings", name, "keys of experiment.readings")
    changed = {key for key in choices if choices[key] != base[key]}
    reading = str(exp.reading)
    run, skipped = [], {}
    for part in parts:
        if part == "fig4" and fig4_readings != "all" and reading not in fig4_readings:
            skipped[part] = "not in experiment.fig4.readings"
        elif reading != "base" and bool(exp.skip_unaffected) and not changed & part_choices(part, choices):
            skipped[part] = "not affected by this reading's choices"
        else:
            run.append(part)
    return run, skipped


def run(ctx: Context) -> dict:
    """One reading: every part it affects, ``claims.csv`` and ``reading.json`` in the job directory."""
    exp = ctx.exp
    if ctx.cfg.memory.get("path"):
        fail(
            "memory.path",
            ctx.cfg.memory.path,
            "null with experiment=fidelity, which explores the memories of every reading itself",
        )
    base, choices = reading_choices(exp)
    check_configured(ctx, base)
    parts, skipped = planned_parts(exp, base, choices)
    reading = str(exp.reading)
    changed = {key: value for key, value in choices.items() if value != base[key]}
    ctx.log(
        f"fidelity: reading {reading} ({', '.join(f'{k}={v}' for k, v in changed.items()) or 'the defaults'}); "
        f"parts {', '.join(parts) or 'none'}" + "".join(f"; {p} skipped: {why}" for p, why in skipped.items())
    )
    rows, seconds = [], {}
    for part in parts:
        start = time.perf_counter()
        rows.extend(PART_RUNNERS[part](ctx, reading, choices))
        seconds[part] = time.perf_counter() - start
        ctx.log(f"fidelity: {part} done in {seconds[part]:.1f} s")
    write_csv(ctx.out_dir / "claims.csv", rows)
    write_text(
        ctx.out_dir / "reading.json",
        json.dumps(
            {
                "reading": reading,
                "changed": changed,
                "choices": choices,
                "parts": parts,
                "skipped": skipped,
                "seconds": seconds,
            },
            indent=2,
            sort_keys=True,
        )
        + "\n",
    )
    for row in rows:
        ctx.metrics[f"claim/{row['claim']}"] = row["value"]
    ctx.log(format_table(rows, ["claim", "value", "low", "high", "n", "verdict"]))
    if not _in_multirun():  # a single job is its own table; a multirun's is gathered at its end
        gather(ctx.out_dir, ctx.out_dir)
    return {"claims": rows}


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    except (ImportError, ValueError):
        return False


try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - Hydra < 1.1
    Callback = object  # type: ignore[misc,assignment]


class GatherTable(Callback):
    """Hydra callback: at the end of a multirun, :func:`gather` its jobs into the sweep directory."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        try:
            rows = gather(sweep_dir)
        except FileNotFoundError as err:  # every job failed: their failed.json say why
            print(f"lazyq: fidelity: {err}", file=sys.stderr)
            return
        counts = {v: sum(row["reproduces"] == v for row in rows) for v in VERDICTS}
        print(
            f"lazyq: fidelity: {len(rows)} (claim, reading) values in {sweep_dir}/results.csv and summary.md "
            f"({counts['yes']} yes, {counts['no']} no, {counts['unresolved']} unresolved)",
            flush=True,
        )


def main(argv: Optional[Iterable[str]] = None) -> int:
    """``python -m lazyq_torch.experiments.fidelity SWEEP_DIR [OUT_DIR]``: gather a sweep's table."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m lazyq_torch.experiments.fidelity",
        description="Gather the jobs of an experiment=fidelity sweep into one table.",
    )
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("out_dir", type=Path, nargs="?")
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        rows = gather(args.sweep_dir, args.out_dir)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{len(rows)} rows -> {(args.out_dir or args.sweep_dir) / 'results.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
