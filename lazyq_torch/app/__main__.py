"""``python -m lazyq_torch.app``: the app, as ``lazyq`` and ``python -m lazyq_torch`` run it."""

from lazyq_torch.app import main

main()
