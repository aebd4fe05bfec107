"""The Hydra app: ``lazyq`` and ``python -m lazyq_torch`` (DESIGN.md section 7).

One job = one experiment: validate the config, build the components, run, write every output
(CSV, PNG, TensorBoard events) under the job directory, and record completion.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Optional

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.config import ConfigError, validate
from lazyq_torch.experiments.common import Context, config_yaml

OmegaConf.register_new_resolver("range", lambda start, stop, step=1: list(range(start, stop, step)), replace=True)

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def _progress(setting: Any) -> bool:
    if setting == "auto":
        return sys.stderr.isatty() and not os.environ.get("CI")
    return bool(setting)


def flat_hparams(cfg: DictConfig) -> dict[str, Any]:
    """The hyper-parameters of a job for TensorBoard's HPARAMS view.

    The key set depends only on the experiment's config tree, so every job of a sweep has the
    same keys (TensorBoard needs that to show them side by side). Lists become strings.
    """
    from hydra.core.hydra_config import HydraConfig

    container = OmegaConf.to_container(cfg, resolve=True)
    out: dict[str, Any] = {}

    def visit(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key != "_target_":
                    visit(value, f"{prefix}{key}.")
        elif isinstance(node, (bool, int, float, str)):
            out[prefix[:-1]] = node
        elif node is None:
            out[prefix[:-1]] = "null"
        else:
            out[prefix[:-1]] = str(node)

    visit(container, "")
    try:
        for group, choice in HydraConfig.get().runtime.choices.items():
            if not group.startswith("hydra"):
                out[f"choice.{group}"] = str(choice)
    except ValueError:  # outside a Hydra job (tests calling run_job directly)
        pass
    return out


def run_job(cfg: DictConfig, out_dir: Optional[Path] = None) -> dict:
    """Run one job of the app; ``out_dir`` defaults to Hydra's job output directory."""
    validate(cfg)
    # FAISS announces each instruction set it tries at INFO level; keep job logs readable.
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)
    if out_dir is None:
        from hydra.core.hydra_config import HydraConfig

        out_dir = Path(HydraConfig.get().runtime.output_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.get("n_threads"):
        torch.set_num_threads(int(cfg.n_threads))
        try:
            import faiss

            faiss.omp_set_num_threads(int(cfg.n_threads))
        except ImportError:  # pragma: no cover
            pass
    writer = None
    if cfg.get("tensorboard", True):
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(out_dir / "tensorboard"))
        writer.add_text("config", "```yaml\n" + config_yaml(cfg) + "\n```")
    ctx = Context(cfg=cfg, out_dir=out_dir, device=torch.device(cfg.device), progress=_progress(cfg.progress),
                  writer=writer)
    runner = hydra.utils.get_method(cfg.experiment.runner)
    start = time.perf_counter()
    result = runner(ctx)
    seconds = time.perf_counter() - start
    if writer is not None:
        metrics = {f"hparam/{k}": float(v) for k, v in sorted(ctx.metrics.items())}
        writer.add_hparams(flat_hparams(cfg), metrics, run_name=".")
        writer.add_scalar("charts/job_seconds", seconds, 0)
        writer.close()
    done = {"experiment": cfg.experiment.name, "seconds": seconds, "metrics": ctx.metrics}
    with open(out_dir / "done.json.tmp", "w") as handle:
        json.dump(done, handle, indent=2)
    os.replace(out_dir / "done.json.tmp", out_dir / "done.json")
    ctx.log(f"outputs in {out_dir} ({seconds:.1f} s)")
    return result


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> Optional[float]:
    try:
        run_job(cfg)
    except ConfigError as err:
        print(f"lazyq: config error: {err}", file=sys.stderr)
        sys.exit(2)
    return None


def main() -> None:
    """Console entry point (``lazyq``)."""
    _hydra_main()


if __name__ == "__main__":
    main()
