"""``python -m lazyq_torch``: the same Hydra app as the ``lazyq`` console script."""

from lazyq_torch.app import main

main()
