# SLURM clusters through submitit (pip install '.[slurm]'): one sbatch array job per
# multirun, one task per Hydra job. `lazyq -m hydra/launcher=slurm hydra.launcher.partition=cpu ...`
# Every field of the plugin's `submitit_slurm` schema can be overridden the same way
# (qos, account, constraint, gres, gpus_per_node, additional_parameters, setup, ...).
# The sweep directory (hydra.sweep.dir) must be on a filesystem the compute nodes share.
defaults:
  - submitit_slurm

partition: null          # SLURM partition (sbatch --partition); null = the cluster's default
timeout_min: 240         # wall-clock limit per job, minutes (fig4 at 200k entries and fig11 need hours on 1 core)
cpus_per_task: 2         # cores per job; the app uses `n_threads` of them (set n_threads=2 to use both)
mem_gb: 8                # memory per job, GB (fig4's 200k self-join needs about 4)
gpus_per_node: null      # e.g. 1 with device=cuda
tasks_per_node: 1
nodes: 1
array_parallelism: 64    # jobs of one multirun running at once
name: ${hydra.job.name}
