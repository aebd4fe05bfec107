"""Sweeps past one machine: launcher configs, a real 2-job multirun, lazyq-collect,
and TensorBoard's HPARAMS view of a sweep.

One real multirun (2 jobs in parallel through the joblib launcher, ~5 s of Hydra/torch start-up
each) is shared by the tests of this module.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from lazyq_torch import collect
from lazyq_torch.app import CONFIG_DIR

LAUNCHERS = sorted(p.stem for p in (Path(CONFIG_DIR) / "hydra" / "launcher").glob("*.yaml"))


def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)


# ------------------------------------------------------------------------------ launcher configs
def test_the_project_ships_its_launcher_configs():
    assert {"local", "slurm", "slurm_local", "ray_cluster"} <= set(LAUNCHERS)


def test_slurm_local_has_the_generic_fields_of_slurm():
    slurm, local = (
        composed("hydra/launcher=slurm").hydra.launcher,
        composed("hydra/launcher=slurm_local").hydra.launcher,
    )
    assert local._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher"
    generic = ("timeout_min", "cpus_per_task", "tasks_per_node", "mem_gb", "nodes", "name")
    assert {k: local[k] for k in generic} == {k: slurm[k] for k in generic}
    assert "partition" not in local and "array_parallelism" not in local


def test_a_sweep_runs_on_a_local_ray_instance(tmp_path):
    """hydra/launcher=ray_cluster with ray.init.address=null starts a Ray instance on this machine
    (Ray >= 2.59 makes and uses a token for it itself). Runs where the cluster extra is installed."""
    pytest.importorskip("ray")
    pytest.importorskip("hydra_plugins.hydra_ray_launcher")
    sweep_dir = tmp_path / "multirun"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "-m",
            "hydra/launcher=ray_cluster",
            "hydra.launcher.ray.init.address=null",
            "seed=0,1",
            "experiment.n_runs=2",
            "experiment.n_steps=10",
            f"hydra.sweep.dir={sweep_dir}",
            "progress=false",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 2 and all((job / "done.json").exists() and (job / "results.csv").exists() for job in jobs)


def test_a_sweep_runs_on_the_slurm_local_launcher(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep_dir = tmp_path / "multirun"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "-m",
            "hydra/launcher=slurm_local",
            "seed=0,1",
            "experiment.n_runs=2",
            "experiment.n_steps=10",
            "hydra.launcher.cpus_per_task=1",
            "hydra.launcher.mem_gb=1",
            f"hydra.sweep.dir={sweep_dir}",
            "progress=false",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    jobs = job_dirs(sweep_dir)
    assert len(jobs) == 2 and all((job / "done.json").exists() and (job / "results.csv").exists() for job in jobs)
    assert (sweep_dir / ".submitit").is_dir()  # the jobs went through submitit


@pytest.mark.parametrize("launcher", LAUNCHERS + ["joblib", "submitit_slurm"])
def test_launcher_composes_with_every_experiment_option(launcher):
    cfg = composed(f"hydra/launcher={launcher}", "experiment=fig9", "aggregator=min")
    assert str(cfg.hydra.launcher._target_).startswith("hydra_plugins.")
    assert cfg.experiment.name == "fig9"


def test_local_launcher_is_joblib_with_two_workers():
    cfg = composed("hydra/launcher=local")
    assert cfg.hydra.launcher._target_ == "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"
    assert cfg.hydra.launcher.n_jobs == 2
    assert composed("hydra/launcher=local", "hydra.launcher.n_jobs=8").hydra.launcher.n_jobs == 8


def test_slurm_launcher_fields_and_overrides():
    cfg = composed(
        "hydra/launcher=slurm",
        "hydra.launcher.partition=cpu",
        "hydra.launcher.timeout_min=30",
        "hydra.launcher.cpus_per_task=4",
        "hydra.launcher.mem_gb=16",
    )
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (launcher.partition, launcher.timeout_min, launcher.cpus_per_task, launcher.mem_gb) == ("cpu", 30, 4, 16)
    # The plugin's structured schema rejects a misspelt field at composition.
    with pytest.raises(Exception, match="partiton"):
        composed("hydra/launcher=slurm", "hydra.launcher.partiton=cpu")


def test_slurm_launcher_instantiates_without_a_cluster():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    cfg = composed("hydra/launcher=slurm", "hydra.launcher.partition=cpu")
    launcher = instantiate(cfg.hydra.launcher)
    assert type(launcher).__name__ == "SlurmLauncher"
    assert launcher.params["partition"] == "cpu" and launcher.params["timeout_min"] == 240


def test_ray_launcher_composes_without_the_plugin():
    cfg = composed("hydra/launcher=ray_cluster")
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
    # The schema of hydra_ray_launcher's RayLauncherConf: _target_ and ray.{init, remote}.
    assert launcher["_target_"] == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert set(launcher) == {"_target_", "ray"} and set(launcher["ray"]) == {"init", "remote"}
    assert launcher["ray"]["init"]["address"] == "auto"
    # Present so the launcher's setdefault leaves it alone (ray.init refuses it on a running cluster).
    assert "object_store_memory" in launcher["ray"]["init"]
    assert launcher["ray"]["remote"]["num_cpus"] == 1
    try:  # with the plugin installed, the config also validates against its dataclass
        from hydra_plugins.hydra_ray_launcher._config import RayLauncherConf
    except ImportError:
        return
    OmegaConf.merge(OmegaConf.structured(RayLauncherConf), launcher)


# ------------------------------------------------------------------------------ a real multirun
SWEEP_OVERRIDES = [
    "hydra/launcher=local",
    "experiment=fig9",
    "aggregator=min,max",
    "experiment.memory_sizes=[30,60]",
    "experiment.n_runs=2",
    "experiment.n_runs_lazy=2",
    "experiment.n_steps=10",
]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """``lazyq -m hydra/launcher=local experiment=fig9 aggregator=min,max ...``: 2 jobs in parallel."""
    sweep_dir = tmp_path_factory.mktemp("sweep") / "multirun"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    result = subprocess.run(
        [sys.executable, "-m", "lazyq_torch", "-m", *SWEEP_OVERRIDES, f"hydra.sweep.dir={sweep_dir}"],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return sweep_dir


def job_dirs(sweep_dir: Path) -> list[Path]:
    return sorted(p.parent.parent for p in sweep_dir.rglob(".hydra/overrides.yaml"))


def test_joblib_multirun_runs_both_jobs(sweep):
    jobs = job_dirs(sweep)
    assert len(jobs) == 2
    aggregators = set()
    for job in jobs:
        done = json.loads((job / "done.json").read_text())
        assert done["experiment"] == "fig9"
        assert (job / "fig9.png").stat().st_size > 0
        aggregators.add(OmegaConf.load(job / ".hydra" / "config.yaml").aggregator.reduction)
    assert aggregators == {"min", "max"}
    launcher = OmegaConf.load(sweep / "multirun.yaml").hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == 2


def test_collect_concatenates_jobs_with_override_columns(sweep, tmp_path):
    out, png = tmp_path / "all.csv", tmp_path / "all.png"
    assert collect.main([str(sweep), "--out", str(out), "--plot", str(png)]) == 0
    with open(out, newline="") as handle:
        rows = list(csv.DictReader(handle))
    per_job = {}
    for job in job_dirs(sweep):
        with open(job / "results.csv", newline="") as handle:
            per_job[str(job.relative_to(sweep))] = list(csv.DictReader(handle))
    assert len(rows) == sum(len(r) for r in per_job.values())
    assert {r["aggregator"] for r in rows} == {"min", "max"}
    assert {r["job_dir"] for r in rows} == set(per_job)
    assert {r["experiment"] for r in rows} == {"fig9"}
    assert {r["experiment.memory_sizes"] for r in rows} == {"[30,60]"}
    # The results' own columns come through untouched.
    assert {"policy", "memory_size", "run", "performance"} <= set(rows[0])
    assert {r["policy"] for r in rows} == {"random", "center_of_gravity", "acmommt", "lazy_q"}
    by_job = {}
    for row in rows:
        by_job.setdefault(row["job_dir"], []).append(
            {k: row[k] for k in ("policy", "memory_size", "run", "performance")}
        )
    assert by_job == {name: [dict(r) for r in job_rows] for name, job_rows in per_job.items()}
    assert png.stat().st_size > 0


def test_collect_names_the_swept_override_and_the_metric(sweep):
    collection = collect.collect(sweep)
    assert collection.swept == ["aggregator"]
    assert collection.metric == "performance" and collection.by == ["policy", "memory_size"]  # not run
    assert sorted(collection.labels.values()) == ["aggregator=max", "aggregator=min"]
    table = collect.summary(collection)
    assert len(table) == 2 * (3 + 2)  # jobs x (3 baselines + lazy_q at 2 memory sizes)
    assert all(0.0 <= entry["mean"] <= 1.0 and entry["low"] <= entry["mean"] <= entry["high"] for entry in table)


def test_collect_never_pools_conditions_the_jobs_kept_apart(sweep):
    """Each (job, policy, memory size) mean is the job's own summary.csv mean, with its interval."""
    table = collect.summary(collect.collect(sweep))
    ours = {(e["label"], e["policy"], e["memory_size"]): e for e in table}
    for job in job_dirs(sweep):
        label = "aggregator=" + OmegaConf.load(job / ".hydra" / "config.yaml").aggregator.reduction
        with open(job / "summary.csv", newline="") as handle:
            for row in csv.DictReader(handle):
                entry = ours[(label, row["policy"], row["memory_size"])]
                assert entry["n"] == int(row["n"])
                assert entry["mean"] == pytest.approx(float(row["mean"]), rel=1e-12)
                assert entry["ci95"] == pytest.approx(float(row["ci95"]), rel=1e-12, nan_ok=True)


@pytest.mark.parametrize("by", [["--by", "policy,memory_size"], ["--by", "policy", "--by", "memory_size"]])
def test_collect_takes_several_by_columns_and_prints_the_interval(sweep, tmp_path, capsys, by):
    assert collect.main([str(sweep), "--out", str(tmp_path / "c.csv"), "--no-plot", *by]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("job_dir "))
    assert header.split() == ["job_dir", "label", "policy", "memory_size", "n", "mean", "std", "ci95", "low", "high"]
    assert "conditions by: policy, memory_size" in out
    assert collect.main([str(sweep), "--no-plot", "--by", "policy,nonexistent"]) == 2
    assert "'nonexistent': not a column" in capsys.readouterr().err


def test_collect_by_nothing_pools_a_job(sweep, capsys):
    collection = collect.collect(sweep, by="")
    assert collection.by == [] and len(collect.summary(collection)) == 2


def test_collect_skips_and_reports_unfinished_jobs(sweep, tmp_path):
    copy = tmp_path / "partial"
    shutil.copytree(sweep, copy)
    unfinished = job_dirs(copy)[1]
    (unfinished / "done.json").unlink()
    result = subprocess.run(
        [sys.executable, "-m", "lazyq_torch.collect", str(copy), "--no-plot"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "skipped job" in result.stderr and unfinished.name in result.stderr and "done.json" in result.stderr
    with open(copy / "collected.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert rows and {r["job_dir"] for r in rows} == {str(job_dirs(copy)[0].relative_to(copy))}


def test_collect_fails_cleanly_without_jobs(tmp_path, capsys):
    assert collect.main([str(tmp_path)]) == 2
    assert "no job directories" in capsys.readouterr().err


def test_collect_console_script(sweep, tmp_path):
    script = Path(sys.executable).with_name("lazyq-collect")
    if not script.exists():
        pytest.skip("lazyq-collect not installed: pip install -e .")
    result = subprocess.run(
        [str(script), str(sweep), "--out", str(tmp_path / "c.csv"), "--no-plot"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "collected" in result.stdout and (tmp_path / "c.csv").exists()


# ------------------------------------------------------------------------------ TensorBoard
def hparams_of(log_dir: Path) -> dict:
    """The hparams plugin data of one job's TensorBoard run: hparam keys of the session and the
    experiment summary, and the metric tags."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    acc = EventAccumulator(str(log_dir), size_guidance={"tensors": 0, "scalars": 0})
    acc.Reload()
    out = {}
    for tag, content in acc.PluginTagToContent("hparams").items():
        data = plugin_data_pb2.HParamsPluginData.FromString(content)
        if data.HasField("session_start_info"):
            hparams = data.session_start_info.hparams
            out["session"] = set(hparams)
            out["values"] = {name: getattr(value, value.WhichOneof("kind")) for name, value in hparams.items()}
        elif data.HasField("experiment"):
            out["experiment"] = {info.name for info in data.experiment.hparam_infos}
            out["metrics"] = {info.name.tag for info in data.experiment.metric_infos}
    out["scalars"] = set(acc.Tags().get("scalars", []))
    return out


def test_tensorboard_shows_the_jobs_side_by_side(sweep):
    runs = [job / "tensorboard" for job in job_dirs(sweep)]
    # One TensorBoard run per job: every event file directly in the job's tensorboard/ directory
    # (add_hparams with run_name="." writes there too, not into a timestamped sub-run).
    for run in runs:
        assert list(run.glob("events.out.tfevents.*"))
        assert not [p for p in run.rglob("events.out.tfevents.*") if p.parent != run]
    data = [hparams_of(run) for run in runs]
    assert all({"session", "experiment", "metrics"} <= set(d) for d in data)
    first = data[0]
    assert first["session"] == first["experiment"] and "aggregator.reduction" in first["session"]
    # TensorBoard's HPARAMS table takes its columns from one run's experiment summary: every job must
    # carry the same hparam keys and metric tags for the sweep to line up.
    for other in data[1:]:
        assert other["session"] == first["session"]
        assert other["experiment"] == first["experiment"]
        assert other["metrics"] == first["metrics"]
    assert all(d["metrics"] <= d["scalars"] for d in data)
    # beside the derived seed, the base seed and each job's swept value
    assert {d["values"]["override.aggregator"] for d in data} == {"min", "max"}
    assert all(d["values"]["base_seed"] == 0 and d["values"]["seed"] != 0 for d in data)


def test_the_app_is_named_lazyq():
    cfg = composed("hydra/launcher=slurm")
    assert cfg.hydra.job.name == "lazyq" and cfg.hydra.help.app_name == "lazyq"
    result = subprocess.run(
        [sys.executable, "-m", "lazyq_torch", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and result.stdout.startswith("lazyq: ") and "powered by Hydra" not in result.stdout


# ------------------------------------------------------------------------------ extras
def extras() -> dict[str, list[str]]:
    import re

    try:
        import tomllib
    except ImportError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    with open(Path(__file__).resolve().parent.parent / "pyproject.toml", "rb") as handle:
        optional = tomllib.load(handle)["project"]["optional-dependencies"]
    return {name: {re.split(r"[<>=!~ \[;]", r, maxsplit=1)[0].lower() for r in reqs} for name, reqs in optional.items()}


def test_slurm_and_ray_are_separate_extras():
    """A SLURM user installs submitit without Ray (about 50 packages, and it downgrades cloudpickle)."""
    found = extras()
    assert found["slurm"] == {"hydra-submitit-launcher"}
    assert found["ray"] == {"hydra-ray-launcher"}
    assert found["cluster"] == found["slurm"] | found["ray"]


def test_the_notebooks_extra_has_what_executing_them_needs():
    found = extras()["notebooks"]
    assert {"nbconvert", "nbclient", "nbformat", "ipykernel"} <= found
