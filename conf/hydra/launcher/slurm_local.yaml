# The `slurm` launcher's generic fields on this machine (submitit's local executor: one process
# per job, no sbatch): try a SLURM sweep before submitting it,
#   lazyq -m hydra/launcher=slurm_local seed=0,1 ...
# then run the same command with hydra/launcher=slurm (plus its partition, array_parallelism,
# ...: the SLURM-only fields, which submitit's local executor does not take).
defaults:
  - submitit_local

timeout_min: 240         # as in slurm.yaml
cpus_per_task: 2
mem_gb: 8
gpus_per_node: 0         # submitit_local takes an int (slurm.yaml's null means "none requested")
tasks_per_node: 1
nodes: 1
name: ${hydra.job.name}
