# @package hydra.launcher
# Ray clusters: `lazyq -m hydra/launcher=ray_cluster ...` sends every job to a running Ray
# cluster as one remote task. Needs hydra-ray-launcher >= 1.2.2 (1.2.0/1.2.1 pin ray==1.12,
# which has no wheels for Python >= 3.10) on the submitting machine and lazyq_torch installed
# on every node; the sweep directory must be on storage the nodes share.
#
# Written out in full (not `defaults: [ray]`) so that it composes without the plugin installed;
# the fields are the plugin's RayLauncherConf: `ray.init` = kwargs of ray.init(),
# `ray.remote` = kwargs of ray.remote() for each job.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:
    # "auto" joins the cluster started by `ray start --head` / `ray up` (or $RAY_ADDRESS);
    # "ray://HEAD:10001" uses Ray Client from outside the cluster; null starts a local Ray.
    address: auto
    # The launcher sets object_store_memory (75 MB, a CI workaround) unless the key exists, and
    # ray.init refuses it when joining a running cluster: keep it null.
    object_store_memory: null
  remote:
    num_cpus: 1          # cores per job (matches n_threads: 1); set n_threads too when raising it
    num_gpus: 0          # e.g. 1 with device=cuda
    max_retries: 0       # a failed job is reported, not silently rerun
