"""Standard multi-agent environment APIs over the CMOMMT simulator (optional extra ``envs``).

:class:`CMOMMTParallelEnv` is a PettingZoo ``ParallelEnv`` over one CMOMMT environment. PettingZoo
and Gymnasium are optional: ``import lazyq_torch.envs`` never imports them; the first access to
``CMOMMTParallelEnv`` (or ``parallel_env``) does, and raises an ``ImportError`` that says
``pip install 'lazyq_torch[envs]'`` when they are missing.

Example:
    >>> from lazyq_torch.envs import CMOMMTParallelEnv  # doctest: +SKIP
    >>> env = CMOMMTParallelEnv(n_robots=2, n_targets=3, max_steps=10)  # doctest: +SKIP
    >>> observations, infos = env.reset(seed=0)  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

__all__ = ["CMOMMTParallelEnv", "parallel_env"]


def __getattr__(name: str) -> Any:
    # Lazy (PEP 562), so that the core and this package import without PettingZoo installed.
    if name in __all__:
        from lazyq_torch.envs import pettingzoo_env

        return getattr(pettingzoo_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
