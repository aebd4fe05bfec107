"""The app's Hydra configs (``lazyq_torch.conf`` once installed: the ``conf/`` folder of the
repository, shipped in the wheel as this package's data). Hydra finds them as
``pkg://lazyq_torch.conf``; ``lazyq --config-dir DIR`` adds a folder of your own before them."""
