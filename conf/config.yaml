# lazyq: compose simulator, matcher, aggregator, policy and experiment (DESIGN.md section 7).
# `lazyq` runs the default experiment (random vs center-of-gravity vs A-CMOMMT on one setting);
# `lazyq experiment=fig9` reproduces a figure; `lazyq -m ...` sweeps.
defaults:
  - _self_
  - sim: default
  - matcher: cdist
  - aggregator: min
  - policy: random
  - memory: single_robot   # used by lazy policies (built by exploration, or memory.path=FILE)
  - experiment: compare

seed: 0            # base seed of every random draw (counter-based, batch-independent)
device: cpu        # every tensor is made here: cpu, cuda, cuda:1, ...
n_threads: 1       # torch/FAISS threads per job (1 is fastest for per-step searches and parallel sweeps)
progress: auto     # progress bars: auto (only on a terminal), true, false
tensorboard: true  # write TensorBoard events under <job dir>/tensorboard
derive_seed: true  # multirun: each job's seed = hash(seed, the job's overrides), recorded in done.json;
                   # false gives every job the same worlds (paired comparisons across an ablation)

hydra:
  sweep:
    # Deterministic sweep layout: re-running the same `lazyq -m ...` command resumes it
    # (complete jobs are skipped, checked by checksum; unfinished ones are redone).
    dir: multirun/${experiment.name}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra/launcher, hydra.launcher.n_jobs]
