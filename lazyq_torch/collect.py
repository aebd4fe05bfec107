"""Collect the jobs of a Hydra multirun into one table and one plot (console script ``lazyq-collect``).

A multirun (``lazyq -m ...``) writes one directory per job under its sweep directory; each
holds ``.hydra/overrides.yaml``, the experiment's tidy ``results.csv`` and, once the job has
finished, ``done.json``. This module concatenates every finished job's ``results.csv`` rows,
adds one column per override of the job (``aggregator=min`` becomes a column ``aggregator``
with the value ``min``) and the job's directory, writes one CSV, and summarises the main metric
per job and *condition*: by default every results column that identifies one (``policy``,
``memory_size``, ``n_robots``, ...: not the metric, not a replicate such as ``run``), so runs of
different conditions are never pooled; the table gives n, mean, std and the 95% t-interval, the
plot one bar or line per condition. Jobs without ``done.json`` (still running, failed, killed)
are skipped and reported.

A job is its directory (relative to the sweep directory), never Hydra's job number: the number
restarts at 0 in every multirun, so two multiruns into one sweep directory (the default
``multirun/<experiment>``), a sweep resumed with some of its jobs, or one re-run of a failed job
would give two jobs one number.

Usage::

    lazyq-collect multirun/2024-05-01/12-00-00
    lazyq-collect SWEEP_DIR --out ablation.csv --plot ablation.png --metric performance --by policy
    lazyq-collect SWEEP_DIR --by policy,memory_size      # several columns (or --by a --by b)

Only the standard library, PyYAML (a dependency of OmegaConf) and matplotlib are imported, so
the command starts in well under a second.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

from lazyq_torch.files import open_atomic
from lazyq_torch.stats import mean_std_ci

#: Columns tried, in order, as the main metric when ``--metric`` is not given.
METRIC_CANDIDATES = ("performance", "difference", "fraction", "value")
#: Columns that number replicates of one condition (pooled over, never grouped by).
REPLICATE_COLUMNS = ("run", "seed", "episode", "env", "step", "trial", "repeat")
#: Columns added by the collector itself.
JOB_COLUMNS = ("job_dir",)


@dataclass
class Job:
    """One job directory of a multirun.

    Attributes:
        key: the job's directory relative to the sweep directory (``aggregator=min``): what
            identifies the job in the rows (column ``job_dir``) and the summary.
        path: the job directory.
        overrides: the job's overrides as ``{key: value}`` strings, in command-line order.
    """

    key: str
    path: Path
    overrides: dict[str, str]


@dataclass
class Collection:
    """The collected rows of a sweep and what the plot needs.

    Attributes:
        rows: one dict per results row, with the job and override columns first.
        columns: every column, in output order.
        jobs: the collected jobs, by directory.
        skipped: ``(job, reason)`` for every job left out.
        swept: the override keys whose values differ between the collected jobs.
        override_columns: override key -> its column name (``override.<key>`` when the key
            clashes with a results column, e.g. ``policy``).
        metric: the main metric column (None when no numeric column exists).
        by: the columns that split each job's rows into conditions (bars or lines), maybe none.
        labels: job key -> its label in the table and plot: the job's values of the swept
            overrides (``aggregator=min``), its directory where two jobs would share one.
    """

    rows: list[dict[str, Any]]
    columns: list[str]
    jobs: list[Job]
    skipped: list[tuple[Job, str]]
    swept: list[str]
    override_columns: dict[str, str]
    metric: Optional[str]
    by: list[str]
    labels: dict[str, str] = field(default_factory=dict)

    def condition(self, row: dict[str, Any]) -> str:
        """A row's condition as a label (``policy=lazy_q, memory_size=300``), "" without ``by``."""
        if len(self.by) == 1:
            return str(row.get(self.by[0], ""))
        return ", ".join(f"{column}={row.get(column, '')}" for column in self.by)


def parse_override(text: str) -> tuple[str, str]:
    """``"aggregator=min"`` -> ``("aggregator", "min")``; ``+x=1`` -> ``("x", "1")``; ``~x`` -> ``("x", "~")``."""
    text = str(text)
    key, sep, value = text.partition("=")
    if not sep:
        return text.lstrip("~+"), "~" if text.startswith("~") else ""
    return key.lstrip("~+"), value


def find_jobs(sweep_dir: Path) -> list[Job]:
    """Every job directory under ``sweep_dir`` (any ``hydra.sweep.subdir`` layout, several
    multiruns into one directory), in the order of their paths."""
    import yaml

    sweep_dir = Path(sweep_dir)
    jobs = []
    for overrides_file in sorted(sweep_dir.rglob(".hydra/overrides.yaml")):
        path = overrides_file.parent.parent
        with open(overrides_file) as handle:
            overrides = yaml.safe_load(handle) or []
        key = path.relative_to(sweep_dir).as_posix()
        jobs.append(Job(key, path, dict(parse_override(o) for o in overrides)))
    return jobs


def _as_finished(path: Path, name: str) -> bool:
    """True when the job's file ``name`` has the size and sha256 its ``done.json`` records (or
    the ``done.json`` records no files: one written before it listed them)."""
    import hashlib

    try:
        recorded = json.loads((path / "done.json").read_text()).get("files")
    except (OSError, ValueError):
        return False
    if not recorded:
        return True
    info = recorded.get(name)
    if not isinstance(info, dict):
        return False
    data = (path / name).read_bytes()
    return len(data) == info.get("bytes") and hashlib.sha256(data).hexdigest() == info.get("sha256")


def _failure(path: Path) -> str:
    """Why a job has no ``done.json``: the error of its ``failed.json``, else unfinished."""
    try:
        error = json.loads((path / "failed.json").read_text()).get("error")
    except (OSError, ValueError):
        return "no done.json (unfinished, killed or failed)"
    return f"failed: {str(error).splitlines()[0] if error else 'unknown error'}"


def _is_number(text: Any) -> bool:
    try:
        return math.isfinite(float(text))
    except (TypeError, ValueError):
        return False


def _pick(candidates: Sequence[str], columns: Sequence[str]) -> Optional[str]:
    return next((c for c in candidates if c in columns), None)


def condition_columns(rows: Sequence[dict[str, Any]], columns: Sequence[str], metric: Optional[str]) -> list[str]:
    """The results columns that identify a condition: every column but the metric, the other
    metrics of :data:`METRIC_CANDIDATES`, the replicates (:data:`REPLICATE_COLUMNS`) and
    measurements (numeric columns with a distinct value in most rows)."""
    chosen = []
    for column in columns:
        if column == metric or column in METRIC_CANDIDATES or column in REPLICATE_COLUMNS:
            continue
        values = [row.get(column) for row in rows]
        if all(_is_number(v) for v in values) and len(set(values)) > max(2, len(values) // 2):
            continue
        chosen.append(column)
    return chosen


def collect(sweep_dir: Path, metric: Optional[str] = None, by: Union[None, str, Sequence[str]] = None) -> Collection:
    """Read every finished job of the multirun in ``sweep_dir``.

    Args:
        sweep_dir: the multirun's ``hydra.sweep.dir``.
        metric: the value column to plot; default the first of :data:`METRIC_CANDIDATES`
            present, else the last column that is numeric in every row.
        by: the columns splitting a job's rows into conditions (a list, or one string, commas
            separating several); default every condition column (:func:`condition_columns`),
            ``""`` for none.

    Raises:
        FileNotFoundError: ``sweep_dir`` does not exist or holds no job directory.
        ValueError: ``metric`` or a ``by`` column is not a column of the results.
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"{sweep_dir} is not a directory")
    jobs = find_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(f"no job directories (with .hydra/overrides.yaml) under {sweep_dir}")

    collected, skipped, results = [], [], {}
    for job in jobs:
        if not (job.path / "done.json").exists():
            skipped.append((job, _failure(job.path)))
        elif not (job.path / "results.csv").exists():
            skipped.append((job, "no results.csv"))
        elif not _as_finished(job.path, "results.csv"):
            skipped.append((job, "results.csv differs from the one its done.json records"))
        else:
            with open(job.path / "results.csv", newline="") as handle:
                results[job.key] = list(csv.DictReader(handle))
            collected.append(job)

    result_columns: list[str] = []
    for rows in results.values():
        for row in rows[:1]:
            result_columns.extend(c for c in row if c not in result_columns)
    keys: list[str] = []
    for job in collected:
        keys.extend(k for k in job.overrides if k not in keys)
    taken = set(result_columns) | set(JOB_COLUMNS)
    override_columns = {k: (f"override.{k}" if k in taken else k) for k in keys}
    swept = [k for k in keys if len({job.overrides.get(k) for job in collected}) > 1]

    rows = []
    for job in collected:
        base = {"job_dir": job.key}
        base.update({override_columns[k]: job.overrides.get(k, "") for k in keys})
        rows.extend({**base, **row} for row in results[job.key])
    columns = list(JOB_COLUMNS) + list(override_columns.values()) + result_columns

    if metric is None:
        metric = _pick(METRIC_CANDIDATES, result_columns)
        if metric is None:
            numeric = [c for c in result_columns if rows and all(_is_number(r.get(c)) for r in rows)]
            metric = numeric[-1] if numeric else None
    elif metric not in result_columns:
        raise ValueError(f"--metric {metric!r} is not a column of results.csv (columns: {result_columns})")
    if by is None:
        by = condition_columns(rows, result_columns, metric)
    else:
        by = [c.strip() for part in ([by] if isinstance(by, str) else by) for c in str(part).split(",") if c.strip()]
        unknown = [c for c in by if c not in columns]
        if unknown:
            raise ValueError(f"--by {', '.join(map(repr, unknown))}: not a column (columns: {columns})")
    labels = {
        job.key: " ".join(f"{k}={job.overrides[k]}" for k in swept if k in job.overrides) or job.key
        for job in collected
    }
    shared = {label for label in labels.values() if list(labels.values()).count(label) > 1}
    labels = {key: (f"{label} ({key})" if label in shared and label != key else label) for key, label in labels.items()}
    return Collection(rows, columns, collected, skipped, swept, override_columns, metric, list(by), labels)


def summary(collection: Collection) -> list[dict[str, Any]]:
    """n, mean, standard deviation and the 95% t-interval (``ci95`` its half-width, ``low``,
    ``high``) of the metric per job and condition: the plotted numbers."""
    if collection.metric is None:
        return []
    groups: dict[tuple, list[float]] = {}
    for row in collection.rows:
        if _is_number(row.get(collection.metric)):
            key = (row["job_dir"], *(row.get(column, "") for column in collection.by))
            groups.setdefault(key, []).append(float(row[collection.metric]))
    out = []
    for (job, *condition), values in groups.items():
        stats = mean_std_ci(values)
        out.append(
            {
                "job_dir": job,
                "label": collection.labels[job],
                **dict(zip(collection.by, condition)),
                **stats,
                "low": stats["mean"] - stats["ci95"],
                "high": stats["mean"] + stats["ci95"],
            }
        )
    return out


def write_rows(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open_atomic(path, newline="") as handle:  # following no link (lazyq_torch.files)
        writer = csv.DictWriter(handle, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


def plot(collection: Collection, path: Path, title: Optional[str] = None) -> Path:
    """Bars (or lines, when one numeric override is swept) of the metric per job and series."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    table = summary(collection)
    jobs = [job.key for job in collection.jobs]
    series_values: list[str] = []
    for entry in table:
        value = collection.condition(entry)
        if value not in series_values:
            series_values.append(value)
    index = {(e["job_dir"], collection.condition(e)): e for e in table}
    # A line only for a numeric sweep of 3+ values (sim.arena_radius=1,3,5); seeds are categories.
    numeric_x = (
        len(collection.swept) == 1
        and collection.swept[0] != "seed"
        and len(jobs) >= 3
        and all(_is_number(job.overrides.get(collection.swept[0])) for job in collection.jobs)
    )

    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(jobs) * max(1, len(series_values)) ** 0.5 + 3), 4.5))
    if numeric_x:
        key = collection.swept[0]
        order = sorted(collection.jobs, key=lambda job: float(job.overrides[key]))
        xs = [float(job.overrides[key]) for job in order]
        for value in series_values:
            points = [(x, index.get((job.key, value))) for x, job in zip(xs, order)]
            points = [(x, e) for x, e in points if e is not None]
            ax.errorbar(
                [x for x, _ in points],
                [e["mean"] for _, e in points],
                yerr=[e["std"] for _, e in points],
                marker="o",
                capsize=3,
                label=value or None,
            )
        ax.set_xlabel(key)
    else:
        width = 0.8 / max(1, len(series_values))
        for s, value in enumerate(series_values):
            xs, means, stds = [], [], []
            for i, job in enumerate(jobs):
                entry = index.get((job, value))
                if entry is not None:
                    xs.append(i - 0.4 + width * (s + 0.5))
                    means.append(entry["mean"])
                    stds.append(entry["std"])
            ax.bar(xs, means, width=width, yerr=stds, capsize=3, label=value or None)
        ax.set_xticks(
            range(len(jobs)),
            [collection.labels[j] for j in jobs],
            rotation=20 if len(jobs) > 3 else 0,
            ha="right" if len(jobs) > 3 else "center",
            fontsize=8,
        )
        ax.set_xlabel(" ".join(collection.swept) or "job")
    ax.set_ylabel(f"{collection.metric} (mean ± std over rows)")
    if collection.by and any(series_values):
        ax.legend(title=", ".join(collection.by) if len(collection.by) == 1 else None, fontsize=8)
    ax.set_title(title or f"{len(jobs)} jobs", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open_atomic(path, "wb") as handle:  # following no link (lazyq_torch.files)
        fig.savefig(handle, format=path.suffix.lstrip(".") or "png", dpi=110)
    plt.close(fig)
    return path


def _format(table: Sequence[dict[str, Any]]) -> str:
    if not table:
        return "(nothing to summarise)"
    columns = list(table[0])
    cells = [
        [f"{v:.4f}" if isinstance(v, float) else str(v) for v in (row.get(c, "") for c in columns)] for row in table
    ]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``lazyq-collect SWEEP_DIR [--out FILE.csv] [--plot FILE.png] [--metric NAME] [--by COLUMN]``."""
    parser = argparse.ArgumentParser(
        prog="lazyq-collect",
        description="Concatenate the results.csv of every finished job of a multirun (one column per "
        "override, plus the job's directory) into one CSV, and plot the main metric per job.",
    )
    parser.add_argument("sweep_dir", type=Path, help="the multirun's hydra.sweep.dir")
    parser.add_argument("--out", type=Path, default=None, help="CSV to write (default SWEEP_DIR/collected.csv)")
    parser.add_argument("--plot", type=Path, default=None, help="PNG to write (default SWEEP_DIR/collected.png)")
    parser.add_argument("--no-plot", action="store_true", help="write the CSV only")
    parser.add_argument(
        "--metric", default=None, help=f"column to plot (default: first of {', '.join(METRIC_CANDIDATES)} present)"
    )
    parser.add_argument(
        "--by",
        action="append",
        default=None,
        help="column(s) splitting each job's rows into conditions, comma-separated or "
        "repeated (default: every column that identifies a condition, e.g. policy and "
        "memory_size; '' for none)",
    )
    args = parser.parse_args(argv)

    try:
        by = None if args.by is None else ("" if args.by == [""] else args.by)
        collection = collect(args.sweep_dir, metric=args.metric, by=by)
    except (FileNotFoundError, ValueError) as err:
        print(f"lazyq-collect: {err}", file=sys.stderr)
        return 2
    for job, reason in collection.skipped:
        print(f"lazyq-collect: skipped job {job.path}: {reason}", file=sys.stderr)
    if not collection.jobs:
        print(f"lazyq-collect: no finished job in {args.sweep_dir}", file=sys.stderr)
        return 1
    out = write_rows(args.out or args.sweep_dir / "collected.csv", collection.rows, collection.columns)
    print(
        f"collected {len(collection.rows)} rows from {len(collection.jobs)} jobs "
        f"({len(collection.skipped)} skipped); swept: {', '.join(collection.swept) or 'nothing'}; "
        f"conditions by: {', '.join(collection.by) or 'nothing'}"
    )
    print(f"wrote {out}")
    if collection.metric is not None:
        print(_format(summary(collection)))
        if not args.no_plot:
            experiments = set()
            for job in collection.jobs:
                try:
                    experiments.add(json.loads((job.path / "done.json").read_text()).get("experiment", "?"))
                except (OSError, ValueError):
                    pass
            title = f"{', '.join(sorted(experiments))}: {collection.metric} per job ({args.sweep_dir.name})"
            print(f"wrote {plot(collection, args.plot or args.sweep_dir / 'collected.png', title)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
