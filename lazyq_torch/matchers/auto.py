"""``auto``: the fastest exact backend for where the keys live."""

from __future__ import annotations

import torch
from torch import Tensor

from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.base import Matcher
from lazyq_torch.matchers.cdist import CdistMatcher
from lazyq_torch.matchers.faiss_backends import FaissFlatMatcher
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES


class AutoMatcher(Matcher):
    """Exact k-NN by the fastest exact backend, chosen at the first :meth:`add`.

    Rule: keys on a CPU device (``device``, else the first keys' device; numpy is CPU) ->
    :class:`FaissFlatMatcher`, or with ``kernel=True`` the compiled L1 kernel
    (:class:`CdistMatcher` with ``kernel=True``, several times faster than FAISS flat at every
    size, see ``benchmarks/README.md``) when it builds on this machine; keys on an accelerator
    -> :class:`CdistMatcher` there (FAISS would copy everything to CPU and back).

    Among the library backends, measured on the development machine (2 vCPU Xeon, d = 32,
    k = 10, raw backend calls, best of 5, 1 thread / 2 threads), FAISS flat wins at every size,
    tiny ones included, so there is no size threshold on CPU (the compiled kernel, opt-in with
    ``kernel=True``, is 3-9x faster than FAISS flat again from N = 10k, B = 300 on, and never
    slower: ``benchmarks/README.md``):

    ============  =========================  =========================
    N x B         cdist + topk (ms)          FAISS flat (ms)
    ============  =========================  =========================
    100 x 1       0.020 / 0.022              0.014 / 0.010
    600 x 10      0.19 / 0.15                0.09 / 0.06
    10k x 10      2.0 / 1.1                  1.1 / 0.6
    10k x 300     63 / 34                    31 / 13
    100k x 300    619 / 357                  218 / 114
    ============  =========================  =========================

    Args:
        device: where keys live; None follows the first added keys.
        n_threads: threads during ``add``/``search`` of the chosen backend; None leaves the
            global setting.
        max_block_bytes: distance block budget of the cdist backend and the tie candidates.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator.
        kernel: on CPU, prefer the compiled L1 kernel to FAISS flat (default False).
    """

    def __init__(
        self,
        *,
        device: str | torch.device | None = None,
        n_threads: int | None = None,
        max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
        tie_break: str = "random",
        seed: int = 0,
        kernel: bool = False,
    ) -> None:
        super().__init__(tie_break=tie_break, seed=seed)
        self.kernel = bool(kernel)
        self.device = torch.device(device) if device is not None else None
        self.n_threads = n_threads
        self.max_block_bytes = int(max_block_bytes)
        self._backend: Matcher | None = None

    @property
    def backend(self) -> Matcher | None:
        """The backend chosen at the first add (None before it); it does the raw searches only,
        the tie-breaking uses this matcher's generator."""
        return self._backend

    def _add(self, keys: Tensor) -> None:
        if self._backend is None:
            device = self.device if self.device is not None else keys.device
            if device.type == "cpu" and self.kernel and kernels.available():
                self._backend = CdistMatcher(device=device, n_threads=self.n_threads,
                                             max_block_bytes=self.max_block_bytes, tie_break=self.tie_break,
                                             kernel=True)
            elif device.type == "cpu":
                self._backend = FaissFlatMatcher(n_threads=self.n_threads, tie_break=self.tie_break)
            else:
                self._backend = CdistMatcher(
                    device=device,
                    n_threads=self.n_threads,
                    max_block_bytes=self.max_block_bytes,
                    tie_break=self.tie_break,
                )
        self._backend.add(keys)

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        return self._backend._search_raw(queries, k)

    def _reset(self) -> None:
        self._backend = None

    def _describe(self) -> str:
        return f"backend={type(self._backend).__name__ if self._backend is not None else None}, "
