# Local parallel sweeps: `lazyq -m hydra/launcher=local ...` runs jobs in 2 worker processes
# (hydra-joblib-launcher, a core dependency). Each job keeps `n_threads: 1` (config.yaml): with
# per-step searches one thread per job is fastest, and two jobs fill two cores.
# More workers: hydra.launcher.n_jobs=8 (or -1 for one per core).
defaults:
  - joblib

n_jobs: 2
