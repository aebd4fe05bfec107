"""Building the policies an experiment evaluates from their config nodes."""

from __future__ import annotations

from omegaconf import DictConfig

from lazyq_torch.experiments.common import Context, build_policy, policy_name
from lazyq_torch.policies.base import Policy


def selected_policies(ctx: Context) -> dict[str, DictConfig]:
    """The policies of a comparison: the top-level ``policy`` first, then ``experiment.policies``."""
    nodes = {selected_name(ctx): ctx.cfg.policy}
    for name, node in (ctx.exp.get("policies") or {}).items():
        if not any(other is node or other == node for other in nodes.values()):
            nodes.setdefault(str(name), node)
    return nodes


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
