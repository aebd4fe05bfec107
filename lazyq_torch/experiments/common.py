"""What every experiment shares: the job context, tidy tables, statistics, plots, TensorBoard."""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.files import open_atomic
from lazyq_torch.policies.base import Policy
from lazyq_torch.stats import mean_std_ci
from lazyq_torch.sim.cmommt import CMOMMT

_LOG = logging.getLogger("lazyq_torch.experiments")


def summarize(rows: Iterable[Mapping[str, Any]], by: Sequence[str], value: str) -> list[dict[str, Any]]:
    """Group tidy rows by the ``by`` columns and summarise ``value`` (n, mean, std, ci95)."""
    groups: dict[tuple, list[float]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in by), []).append(float(row[value]))
    return [{**dict(zip(by, key)), **mean_std_ci(vals)} for key, vals in groups.items()]


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write tidy rows (one dict per row, same keys) to ``path`` atomically, following no link
    (:func:`lazyq_torch.files.open_atomic`)."""
    path = Path(path)
    columns: list[str] = []
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    with open_atomic(path, newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def format_table(rows: Sequence[Mapping[str, Any]], columns: Optional[Sequence[str]] = None) -> str:
    """Aligned plain-text table (floats with 4 decimals)."""
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())

    def fmt(v: Any) -> str:
        return f"{v:.4f}" if isinstance(v, float) else str(v)

    cells = [[fmt(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines.extend("  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells)
    return "\n".join(lines)


@dataclass
class Context:
    """Everything an experiment runner needs from the app.

    Attributes:
        cfg: the whole resolved config.
        out_dir: the job directory (Hydra's run or sweep sub-directory); every output goes here.
        device: torch device of every tensor.
        progress: show progress bars.
        writer: TensorBoard ``SummaryWriter`` of the job (one run per job), or None.
        metrics: final scalar metrics for ``add_hparams`` (filled by the experiment).
    """

    cfg: DictConfig
    out_dir: Path
    device: torch.device
    progress: bool = False
    writer: Any = None
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def exp(self) -> DictConfig:
        return self.cfg.experiment

    def __getstate__(self) -> dict:
        """Pickled for sweep workers (:mod:`lazyq_torch.experiments.parallel`) without the
        TensorBoard writer: the parent logs; a worker only returns its results."""
        return {**self.__dict__, "writer": None}

    def log(self, message: str) -> None:
        """Report ``message`` (a table, a progress line) through :mod:`logging`: in a job, the
        console and ``<job dir>/lazyq.log``; printed where logging has no handler for it
        (a runner called from a script or notebook)."""
        if _LOG.isEnabledFor(logging.INFO) and _LOG.hasHandlers():
            _LOG.info(message)
        else:
            print(message, flush=True)


def build_sim(ctx: Context, **overrides: Any) -> CMOMMT:
    """Instantiate the ``sim`` group on the job's device with per-experiment overrides."""
    from hydra.utils import instantiate

    overrides.setdefault("device", ctx.device)
    overrides.setdefault("seed", int(ctx.cfg.seed))
    return instantiate(ctx.cfg.sim, **overrides)


def build_policy(node: DictConfig, **kwargs: Any) -> Policy:
    """Instantiate a ``policy`` node (extra kwargs: e.g. the memory of a lazy policy)."""
    from hydra.utils import instantiate

    return instantiate(node, **kwargs)


_POLICY_NAMES = {
    "RandomPolicy": "random",
    "CenterOfGravityPolicy": "center_of_gravity",
    "ACMOMMTPolicy": "acmommt",
    "LazyQPolicy": "lazy_q",
}


def policy_name(node: DictConfig) -> str:
    """Short name of a policy node (the name of its config file: random, acmommt, lazy_q...)."""
    cls = str(node._target_).rsplit(".", 1)[-1]
    return _POLICY_NAMES.get(cls, cls)


def config_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


# ---------------------------------------------------------------------------------- plots
def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def trajectory_figure(
    robot_pos: torch.Tensor, target_pos: torch.Tensor, arena_radius: float, sensor_range: Sequence[float], title: str
):
    """The paper's Fig. 2 / Fig. 10 style plot of one environment.

    Args:
        robot_pos: (T + 1, R, 2); target_pos: (T + 1, M, 2).
        arena_radius: radius of the disk.
        sensor_range: per-robot ranges (R,), drawn around final robot positions.
    """
    plt = _pyplot()
    robot_pos, target_pos = robot_pos.cpu(), target_pos.cpu()
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.add_patch(plt.Circle((0, 0), arena_radius, fill=False, color="black", lw=1.5))
    for r in range(robot_pos.shape[1]):
        ax.plot(robot_pos[:, r, 0], robot_pos[:, r, 1], ":", lw=0.8, color="tab:blue")
        ax.plot(*robot_pos[-1, r], "o", color="tab:blue", ms=7)
        ax.add_patch(
            plt.Circle(
                tuple(robot_pos[-1, r].tolist()),
                float(sensor_range[r]),
                fill=False,
                color="tab:blue",
                alpha=0.4,
                lw=0.8,
            )
        )
    for m in range(target_pos.shape[1]):
        ax.plot(target_pos[:, m, 0], target_pos[:, m, 1], ".", ms=1.5, color="tab:red")
        ax.plot(*target_pos[-1, m], "s", color="tab:red", ms=6)
    ax.set_xlim(-arena_radius * 1.05, arena_radius * 1.05)
    ax.set_ylim(-arena_radius * 1.05, arena_radius * 1.05)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.plot([], [], "o", color="tab:blue", label="robot (sensor range)")
    ax.plot([], [], "s", color="tab:red", label="target")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def save_figure(fig, path: Path, ctx: Optional[Context] = None, tag: Optional[str] = None) -> Path:
    """Save a figure as PNG (the format of ``path``'s suffix; atomically, following no link:
    :func:`lazyq_torch.files.open_atomic`) and as an image in TensorBoard under ``tag``, then
    close it."""
    plt = _pyplot()
    with open_atomic(path, "wb") as handle:
        fig.savefig(handle, format=Path(path).suffix.lstrip(".") or "png", dpi=110)
    if ctx is not None and ctx.writer is not None and tag:
        ctx.writer.add_figure(tag, fig, close=False)
    plt.close(fig)
    return Path(path)


def heatmap_figure(
    grids: Sequence[tuple[str, Any]],
    x_values: Sequence[float],
    y_values: Sequence[int],
    x_label: str = "arena radius",
    y_label: str = "robots",
    diverging: Sequence[bool] = (),
):
    """Side-by-side heat maps of (len(y), len(x)) grids, e.g. performance over robots x radius."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(grids), figsize=(5.2 * len(grids), 4.6), squeeze=False)
    for i, (ax, (title, grid)) in enumerate(zip(axes[0], grids)):
        grid = torch.as_tensor(grid, dtype=torch.float32)
        if i < len(diverging) and diverging[i]:
            vmax = float(grid.abs().max()) or 1.0
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        else:
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1)
        ax.set_xticks(range(len(x_values)), [f"{x:g}" for x in x_values])
        step = max(1, len(y_values) // 10)
        ax.set_yticks(range(0, len(y_values), step), [str(y) for y in y_values[::step]])
        ax.set_xlabel(x_label)
        ax.set_ylabel(y_label)
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    return fig
