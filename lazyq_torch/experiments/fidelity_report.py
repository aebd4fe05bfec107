"""The report of an ``experiment=fidelity`` sweep: its jobs gathered into tables and figures.

:func:`gather` reads every finished job under a sweep directory (:func:`load_jobs`: its
``reading.json`` and ``claims.csv``) and writes ``results.csv`` (claim x reading -> value,
interval, verdict: :func:`table`), ``summary.md`` (:func:`summary_markdown`),
``fidelity_map.png`` (:func:`map_figure`) and one ``claim_<name>.png`` per claim
(:func:`claim_figure`). A verdict is recomputed from the interval, never read from a job's file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Sequence

from omegaconf import OmegaConf

from lazyq_torch.experiments.common import _pyplot, read_csv, save_figure, write_csv
from lazyq_torch.experiments.fidelity_claims import CLAIMS, CLAIMS_BY_NAME, READING_INDEPENDENT, Claim
from lazyq_torch.stats import VERDICTS, verdict
from lazyq_torch.files import write_text


def _number(value: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def load_jobs(sweep_dir: Path) -> list[dict]:
    """Every finished fidelity job under ``sweep_dir`` (itself included): its reading and claims."""
    jobs = []
    for claims_path in sorted(Path(sweep_dir).rglob("claims.csv")):
        job_dir = claims_path.parent
        if not (job_dir / "reading.json").exists():
            continue
        info = json.loads((job_dir / "reading.json").read_text())
        claims = [
            {**row, **{k: _number(row[k]) for k in ("value", "low", "high")}, "n": int(_number(row["n"]))}
            for row in read_csv(claims_path)
        ]
        jobs.append({**info, "dir": str(job_dir), "claims": claims})
    labels: dict[str, int] = {}
    for job in jobs:  # two jobs of one reading (e.g. a choice swept directly): name them by their changes
        labels[job["reading"]] = labels.get(job["reading"], 0) + 1
    for job in jobs:
        job["label"] = job["reading"]
        if labels[job["reading"]] > 1:
            overrides = ",".join(f"{k}={v}" for k, v in sorted(job["choices"].items()))
            job["label"] = f"{job['reading']}[{Path(job['dir']).name or overrides}]"
    # The order of experiment.readings in the jobs' configs, where Hydra saved them: the longest
    # list (jobs of an earlier study, gathered with newer ones, saved a shorter one).
    readings: list[str] = []
    for job in jobs:
        saved = Path(job["dir"]) / ".hydra" / "config.yaml"
        if saved.exists():
            names = [str(name) for name in OmegaConf.select(OmegaConf.load(saved), "experiment.readings") or {}]
            readings = names if len(names) > len(readings) else readings
    order = {"base": -1, **{name: i for i, name in enumerate(readings) if name != "base"}}
    return sorted(jobs, key=lambda job: (order.get(job["reading"], len(order)), job["label"]))


def table(jobs: Sequence[dict]) -> list[dict]:
    """Long table: one row per (claim, reading) that was measured, with the reading's changes."""
    rows = []
    for job in jobs:
        changed = ", ".join(f"{k}={v}" for k, v in sorted(job["changed"].items())) or "(defaults)"
        for row in job["claims"]:
            spec = CLAIMS_BY_NAME[row["claim"]]
            rows.append(
                {
                    "claim": row["claim"],
                    "figure": spec.figure,
                    "reading": job["label"],
                    "changed": changed,
                    "value": row["value"],
                    "low": row["low"],
                    "high": row["high"],
                    "n": row["n"],
                    "direction": spec.direction,
                    "reproduces": verdict(row["low"], row["high"], spec.direction),
                    "detail": row.get("detail", ""),
                    "quantity": spec.quantity,
                }
            )
    return rows


def cell(jobs_by_label: dict, rows_by_key: dict, claim: Claim, label: str) -> str:
    """The verdict matrix's cell: the verdict, or why the reading has none."""
    row = rows_by_key.get((claim.name, label))
    if row is not None:
        return row["reproduces"]
    skipped = jobs_by_label[label]["skipped"].get(claim.part)
    if claim.name in READING_INDEPENDENT or skipped == "not affected by this reading's choices":
        return "= base"
    return "not run"


def summary_markdown(jobs: Sequence[dict], rows: Sequence[dict]) -> str:
    labels = [job["label"] for job in jobs]
    by_label = {job["label"]: job for job in jobs}
    by_key = {(row["claim"], row["reading"]): row for row in rows}
    claims = [c for c in CLAIMS if any(row["claim"] == c.name for row in rows)]
    lines = [
        "# Reproduction map of the paper's open choices",
        "",
        f"{len(jobs)} readings x {len(claims)} claims. A value is the quantity named in the claim's row; "
        "[low, high] its 95% interval. Verdict: a claim that a quantity is > 0 (or < 0) reproduces "
        "(**yes**) when the whole interval is on that side of 0, is contradicted (**no**) when it is on "
        "the other side, and is **unresolved** when the interval holds 0; a claim of no difference "
        '(= 0) reproduces when the interval holds 0. "= base": the reading changes no choice that the '
        "claim's measurement uses.",
        "",
        "## Readings",
        "",
        "| reading | changes |",
        "|---|---|",
    ]
    lines += [
        f"| {job['label']} | {', '.join(f'{k}={v}' for k, v in sorted(job['changed'].items())) or '(defaults)'} |"
        for job in jobs
    ]
    lines += ["", "## Verdicts", "", "| claim | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for claim in claims:
        lines.append(
            f"| {claim.name} ({claim.figure}) | "
            + " | ".join(cell(by_label, by_key, claim, label) for label in labels)
            + " |"
        )
    lines += ["", "## Which readings reproduce each claim", ""]
    for claim in claims:
        measured = [row for row in rows if row["claim"] == claim.name]
        groups = {v: [row["reading"] for row in measured if row["reproduces"] == v] for v in VERDICTS}
        lines.append(
            f'- **{claim.name}** ({claim.figure}: "{claim.paper}"): yes under '
            f"{', '.join(groups['yes']) or 'no reading'}; no under {', '.join(groups['no']) or 'none'}; "
            f"unresolved under {', '.join(groups['unresolved']) or 'none'}."
        )
    lines += [
        "",
        "## Values",
        "",
        "| claim | quantity | reading | value | 95% interval | n | reproduces? | detail |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for claim in claims:
        for row in (r for r in rows if r["claim"] == claim.name):
            lines.append(
                f"| {claim.name} | {claim.quantity} | {row['reading']} | {row['value']:+.4f} | "
                f"[{row['low']:+.4f}, {row['high']:+.4f}] | {row['n']} | {row['reproduces']} | "
                f"{row['detail']} |"
            )
    return "\n".join(lines) + "\n"


VERDICT_COLORS = {"yes": "tab:green", "no": "tab:red", "unresolved": "tab:gray"}


def claim_figure(claim: Claim, rows: Sequence[dict]):
    """Forest plot of one claim: its value and 95% interval under each reading, 0 marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 1.5 + 0.3 * len(rows)))
    for i, row in enumerate(rows):
        value, low, high = row["value"], row["low"], row["high"]
        color = VERDICT_COLORS[row["reproduces"]]
        if math.isfinite(low) and math.isfinite(high):
            ax.errorbar(value, i, xerr=[[value - low], [high - value]], fmt="o", color=color, capsize=3, ms=4)
        else:
            ax.plot(value, i, "o", color=color, ms=4)
    ax.axvline(0.0, color="black", lw=0.8)
    ax.set_yticks(range(len(rows)), [row["reading"] for row in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(claim.quantity, fontsize=8)
    wanted = {"greater": "> 0", "less": "< 0", "equal": "= 0"}[claim.direction]
    ax.set_title(f"{claim.figure} — {claim.name}: the paper says {wanted}", fontsize=9)
    for name, color in VERDICT_COLORS.items():
        ax.plot([], [], "o", color=color, label=f"reproduces: {name}")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def map_figure(jobs: Sequence[dict], rows: Sequence[dict]):
    """The verdict matrix as a picture: claims x readings, coloured by verdict."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap

    labels = [job["label"] for job in jobs]
    by_label = {job["label"]: job for job in jobs}
    by_key = {(row["claim"], row["reading"]): row for row in rows}
    claims = [c for c in CLAIMS if any(row["claim"] == c.name for row in rows)]
    codes = {"yes": 0, "no": 1, "unresolved": 2, "= base": 3, "not run": 4}
    grid = [[codes[cell(by_label, by_key, claim, label)] for label in labels] for claim in claims]
    fig, ax = plt.subplots(figsize=(max(6.0, 3.2 + 0.55 * len(labels)), 1.8 + 0.36 * len(claims)))
    cmap = ListedColormap(["#4caf50", "#e53935", "#9e9e9e", "#e0e0e0", "#ffffff"])
    ax.imshow(grid, cmap=cmap, vmin=-0.5, vmax=4.5, aspect="auto")
    text = {0: "yes", 1: "no", 2: "?", 3: "=", 4: ""}
    for i, line in enumerate(grid):
        for j, code in enumerate(line):
            ax.text(j, i, text[code], ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(claims)), [f"{c.name} ({c.figure})" for c in claims], fontsize=7)
    ax.set_title(
        "Does the claim reproduce under this reading?\nyes / no / ? unresolved (the interval holds 0) / "
        "= as base (the reading changes nothing it uses)",
        fontsize=8,
    )
    fig.tight_layout()
    return fig


def gather(sweep_dir: Path, out_dir: Optional[Path] = None) -> list[dict]:
    """Gather the jobs under ``sweep_dir`` into ``out_dir`` (default: the same directory):
    ``results.csv``, ``summary.md``, ``fidelity_map.png`` and ``claim_<name>.png``.

    Returns:
        the rows of ``results.csv``.
    """
    sweep_dir = Path(sweep_dir)
    out_dir = Path(out_dir) if out_dir is not None else sweep_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = load_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(f"no fidelity job (claims.csv and reading.json) under {sweep_dir}")
    rows = table(jobs)
    write_csv(out_dir / "results.csv", rows)
    write_text(out_dir / "summary.md", summary_markdown(jobs, rows))
    save_figure(map_figure(jobs, rows), out_dir / "fidelity_map.png")
    for claim in CLAIMS:
        measured = [row for row in rows if row["claim"] == claim.name]
        if measured:
            save_figure(claim_figure(claim, measured), out_dir / f"claim_{claim.name}.png")
    return rows
