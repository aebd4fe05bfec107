"""Standard multi-agent environment APIs over the CMOMMT simulator (optional extra ``envs``).

:class:`CMOMMTParallelEnv` is a PettingZoo ``ParallelEnv`` over one CMOMMT environment;
:class:`CMOMMTTorchRLEnv` is a TorchRL ``EnvBase`` over one batched CMOMMT (E environments, a
group of R robots). PettingZoo, Gymnasium and TorchRL are optional: ``import lazyq_torch.envs``
never imports them; the first access to a class (or ``parallel_env``) imports what it needs, and
raises an ``ImportError`` that says ``pip install 'lazyq_torch[envs]'`` when it is missing.

Examples:
    >>> from lazyq_torch.envs import CMOMMTParallelEnv  # doctest: +SKIP
    >>> env = CMOMMTParallelEnv(n_robots=2, n_targets=3, max_steps=10)  # doctest: +SKIP
    >>> observations, infos = env.reset(seed=0)  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

_MODULES = {
    "CMOMMTParallelEnv": "pettingzoo_env",
    "parallel_env": "pettingzoo_env",
    "CMOMMTTorchRLEnv": "torchrl_env",
}
__all__ = list(_MODULES)


def __getattr__(name: str) -> Any:
    # Lazy (PEP 562), so that the core and this package import without PettingZoo or TorchRL installed.
    if name in _MODULES:
        import importlib

        return getattr(importlib.import_module(f"lazyq_torch.envs.{_MODULES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
