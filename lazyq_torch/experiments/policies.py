"""Building the policies an experiment evaluates from their config nodes."""

from __future__ import annotations

import re
from dataclasses import dataclass

from omegaconf import DictConfig

from lazyq_torch.experiments.common import Context, build_policy, policy_name
from lazyq_torch.policies.base import Policy


@dataclass(frozen=True)
class Selected:
    """One policy of a comparison.

    Attributes:
        label: its name in tables, CSV rows and legends: the config-group choice of the
            top-level policy (``lazy_q``), the key of a baseline in ``experiment.policies``,
            ``<name> (baseline)`` for a baseline named like the top-level policy.
        tag: its name in TensorBoard tags and the job's metrics, the same in every job of a sweep
            over ``policy``: ``policy`` for the top-level one, ``baseline/<name>`` for a baseline.
        node: its config node.
    """

    label: str
    tag: str
    node: DictConfig

    @property
    def file_name(self) -> str:
        """``label`` as a file-name part (``acmommt_baseline``)."""
        return re.sub(r"[^\w.-]+", "_", self.label).strip("_")


def selected_policies(ctx: Context) -> list[Selected]:
    """The policies of a comparison: the top-level ``policy`` first, then each baseline of
    ``experiment.policies``, every one its own row: a baseline named like the top-level policy
    (``policy=acmommt`` beside the built-in ``acmommt``) is labelled ``acmommt (baseline)``."""
    name = selected_name(ctx)
    chosen = [Selected(name, "policy", ctx.cfg.policy)]
    for key, node in (ctx.exp.get("policies") or {}).items():
        key = str(key)
        chosen.append(Selected(f"{key} (baseline)" if key == name else key, f"baseline/{key}", node))
    return chosen


def selected_name(ctx: Context) -> str:
    """Name of the top-level policy: its config-group choice, else derived from its class."""
    from hydra.core.hydra_config import HydraConfig

    try:
        return str(HydraConfig.get().runtime.choices["policy"])
    except (ValueError, KeyError):
        return policy_name(ctx.cfg.policy)


def is_lazy(node: DictConfig) -> bool:
    return str(node.get("_target_", "")).endswith("LazyQPolicy")


def make_policy(ctx: Context, node: DictConfig, memory=None) -> Policy:
    """Instantiate a policy node; a lazy-Q node gets the job's matcher, aggregator and memory."""
    if not is_lazy(node):
        return build_policy(node)
    from lazyq_torch.experiments.lazy import lazy_policy

    return lazy_policy(ctx, node, memory=memory)
