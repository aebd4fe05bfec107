"""A job's hyper-parameters for TensorBoard's HPARAMS view (:func:`flat_hparams`): one key set
shared by every job of a sweep, so that TensorBoard shows them side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from lazyq_torch.app.configs import CONFIG_DIR


_UNION_GROUPS = ("sim", "matcher", "aggregator", "policy", "memory")


def _flatten(node: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            if key not in ("_target_", "_partial_"):
                _flatten(value, f"{prefix}{key}.", out)
    elif isinstance(node, (bool, int, float, str)):
        out[prefix[:-1]] = node
    elif node is None:
        out[prefix[:-1]] = "null"
    else:
        out[prefix[:-1]] = str(node)


def _group_keys(group: str) -> set[str]:
    """Every hparam key any option of a config group can have (e.g. nlist only for faiss_ivf)."""
    keys: set[str] = set()
    for path in sorted((Path(CONFIG_DIR) / group).glob("*.yaml")):
        flat: dict[str, Any] = {}
        _flatten(OmegaConf.to_container(OmegaConf.load(path), resolve=False), f"{group}.", flat)
        keys.update(flat)
    return keys


def flat_hparams(cfg: DictConfig, base_seed: Optional[int] = None, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The hyper-parameters of a job for TensorBoard's HPARAMS view.

    TensorBoard shows the jobs of a sweep side by side only when they share one key set, so the
    keys are the job's whole config tree plus, for the groups that a sweep typically varies
    (sim, matcher, aggregator, policy, memory), the fields of every option of the group, with
    "n/a" where this job's option has no such field. Lists become strings. ``seed`` is the seed
    the job ran with (in a multirun, derived from the base seed and the overrides); beside it,
    ``base_seed`` (the swept or given ``seed``) and one ``override.<key>`` per command-line
    override of the job (``override.seed`` = 0, 1, 2 for ``seed=0,1,2``).
    """
    from hydra.core.hydra_config import HydraConfig

    out: dict[str, Any] = {}
    _flatten(OmegaConf.to_container(cfg, resolve=True), "", out)
    if base_seed is not None:
        out["base_seed"] = int(base_seed)
    for override in overrides:
        key, sep, value = str(override).partition("=")
        if sep and not key.lstrip("+~").startswith("hydra"):
            out[f"override.{key.lstrip('+~')}"] = value
    for group in _UNION_GROUPS:
        for key in _group_keys(group):
            out.setdefault(key, "n/a")
    try:
        for group, choice in HydraConfig.get().runtime.choices.items():
            if not group.startswith("hydra"):
                out[f"choice.{group}"] = str(choice)
    except ValueError:  # outside a Hydra job (tests calling run_job directly)
        pass
    return dict(sorted(out.items()))
