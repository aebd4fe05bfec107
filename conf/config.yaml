# lazyq: compose simulator, matcher, aggregator, policy and experiment (docs/design.md §6).
# `lazyq` runs the default experiment (random vs center-of-gravity vs A-CMOMMT on one setting);
# `lazyq experiment=fig9` reproduces a figure; `lazyq -m ...` sweeps.
defaults:
  - _self_
  - sim: default
  - matcher: auto  # the fastest exact L1 matcher on the device (the compiled kernel on CPU)
  - aggregator: min
  - policy: random
  - memory: single_robot   # used by lazy policies (built by exploration, or memory.path=FILE)
  - experiment: compare
  - override hydra/job_logging: lazyq   # the console as before; <job dir>/lazyq.log keeps it all

seed: 0            # base seed of every random draw (counter-based, batch-independent)
device: cpu        # every tensor is made here: cpu, cuda, cuda:1, ...
n_threads: 1       # torch/FAISS threads per job (1 is fastest for per-step searches and parallel sweeps)
progress: auto     # progress bars: auto (only on a terminal), true, false
tensorboard: true  # write TensorBoard events under <job dir>/tensorboard
derive_seed: true  # multirun: each job's seed = hash(seed, the job's overrides), recorded in done.json;
                   # false gives every job the same worlds (paired comparisons across an ablation)

hydra:
  callbacks:
    failed_jobs:   # a multirun with a failed job exits 1 after all its jobs ran, one line per failure
      _target_: lazyq_torch.app.FailedJobs
  job:
    name: lazyq      # the job's log file (lazyq.log) and SLURM job names
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra/launcher, hydra.launcher.n_jobs]
  help:
    app_name: lazyq
    header: |
      lazyq: lazy (memory-based) Q-learning for robot teams, Touzet's CMOMMT experiments.
      `lazyq` runs the default job (random, center-of-gravity, A-CMOMMT side by side);
      `lazyq experiment=fig9` (fig2, fig3, fig4, fig6_8, fig10, fig11, beyond) reproduces a figure;
      `lazyq -m ... aggregator=min,mean,max` sweeps; `lazyq --config-dir DIR` adds your own configs.
    footer: |
      Docs: README.md and docs/ of lazyq_torch. Hydra's own flags: lazyq --hydra-help
  sweep:
    # Deterministic sweep layout: re-running the same `lazyq -m ...` command resumes it
    # (complete jobs are skipped, checked by checksum; unfinished ones are redone).
    dir: multirun/${experiment.name}
    # One name per job, '/' and '%' percent-encoded: a value with '..' or a path stays inside dir.
    subdir: ${lazyq_job_dirname:${hydra.job.override_dirname}}
