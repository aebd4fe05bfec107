"""``auto``: the fastest exact backend for where the keys live (docs/design.md §7.1)."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.base import Matcher, MatcherCapabilities
from lazyq_torch.matchers.inputs import check_device_argument
from lazyq_torch.matchers.cdist import METRICS, CdistMatcher, KernelMatcher, check_metric
from lazyq_torch.matchers.faiss_backends import FaissFlatMatcher
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES


class AutoMatcher(Matcher):
    """Exact k-NN by the fastest exact backend for where the keys live, chosen at the first :meth:`add`.

    CPU keys (``device``, else the first keys'): :class:`KernelMatcher` where the kernel builds (L1,
    ``kernel=True``), else :class:`FaissFlatMatcher`; accelerator keys: :class:`CdistMatcher` there
    (docs/design.md §7.1). ``remove``, ``replace`` and the state are the backend's; a loaded state
    chooses its backend again, on this machine.

    Args:
        metric: ``"l1"`` (default) or ``"l2"``.
        device: where keys live (refused here when this torch cannot use it); None follows the first keys.
        n_threads: threads of the chosen backend; None leaves the global setting.
        max_block_bytes: distance block budget of the cdist backend and the tie candidates.
        tie_break, seed: the tie rule and the seed of its generator.
        kernel: on CPU, prefer the compiled L1 kernel to FAISS flat where it builds.
    """

    def __init__(
        self,
        *,
        metric: str = "l1",
        device: str | torch.device | None = None,
        n_threads: int | None = None,
        max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
        tie_break: str = "random",
        seed: int = 0,
        kernel: bool = True,
    ) -> None:
        super().__init__(tie_break=tie_break, seed=seed)
        self.metric = check_metric(metric)
        self.kernel = bool(kernel)
        self.device = check_device_argument(device)
        self.n_threads = n_threads
        self.max_block_bytes = int(max_block_bytes)
        self._backend: Matcher | None = None

    @property
    def backend(self) -> Matcher | None:
        """The backend chosen at the first add (None before it): it does the raw searches, this matcher the ties."""
        return self._backend

    @property
    def capabilities(self) -> MatcherCapabilities:
        """Exact, delegable for L1; the engine is the chosen backend's (before the first add: the one it would pick)."""
        if self._backend is not None:
            return dataclasses.replace(self._backend.capabilities, delegate=self.metric == "l1")
        device = self.device.type if self.device is not None else None
        on_cpu = device in (None, "cpu")
        engine = ("kernel" if self._kernel_on_cpu() else "faiss") if on_cpu else "torch"
        return MatcherCapabilities(
            exact=True, metric=self.metric, engine=engine, device=device, delegate=self.metric == "l1", mutable=True
        )

    def _kernel_on_cpu(self) -> bool:
        return self.metric == "l1" and self.kernel and kernels.available()

    def state_config(self) -> dict:
        return {**super().state_config(), "metric": self.metric}

    def stored_keys(self) -> Tensor:
        return self._backend.stored_keys()

    def remove_keys(self, ids: Tensor) -> None:
        self._backend.remove(ids)

    def replace_keys(self, ids: Tensor, keys: Tensor) -> None:
        self._backend.replace_keys(ids, keys)  # checked here already; the backend's ntotal does not change

    def _add(self, keys: Tensor) -> None:
        if self._backend is None:
            device = self.device if self.device is not None else keys.device
            common = {"n_threads": self.n_threads, "tie_break": self.tie_break}
            if device.type != "cpu":
                self._backend = CdistMatcher(
                    METRICS[self.metric], device=device, max_block_bytes=self.max_block_bytes, **common
                )
            elif self._kernel_on_cpu():
                self._backend = KernelMatcher(max_block_bytes=self.max_block_bytes, **common)
            else:
                self._backend = FaissFlatMatcher(metric=self.metric, **common)
        self._backend.add(keys)

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        return self._backend._search_raw(queries, k)

    def _kernel_keys(self):
        return None if self._backend is None else self._backend._kernel_keys()

    def _dense(self) -> bool:
        return self._backend is not None and self._backend._dense()

    def _dense_rows(self) -> int:
        return self._backend._dense_rows()

    def _distances(self, queries: Tensor) -> Tensor:
        return self._backend._distances(queries)

    def _reset(self) -> None:
        self._backend = None

    def _describe(self) -> str:
        backend = type(self._backend).__name__ if self._backend is not None else None
        return f"metric={self.metric!r}, backend={backend}, "
