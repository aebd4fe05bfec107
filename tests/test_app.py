"""Config composition, validation and end-to-end runs of the real app."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.config import ConfigError, validate

CONF = Path(CONFIG_DIR)


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("experiment", options("experiment"))
def test_every_experiment_composes_and_validates(experiment):
    cfg = composed(f"experiment={experiment}")
    validate(cfg)
    assert cfg.experiment.name
    assert cfg.experiment.runner.startswith("lazyq_torch.experiments.")


@pytest.mark.parametrize("group", ["sim", "policy", "matcher", "aggregator"])
def test_every_group_option_instantiates(group):
    for option in options(group):
        cfg = composed(f"{group}={option}")
        node = cfg[group]
        if group == "policy" and str(node._target_).endswith("LazyQPolicy"):
            continue  # needs a memory: covered by the lazy experiments' tests
        obj = instantiate(node)
        assert obj is not None


def test_every_experiment_policy_node_instantiates():
    for experiment in options("experiment"):
        cfg = composed(f"experiment={experiment}")
        for name, node in (cfg.experiment.get("policies") or {}).items():
            if not str(node._target_).endswith("LazyQPolicy"):
                assert instantiate(node) is not None, (experiment, name)


@pytest.mark.parametrize(
    "override, key",
    [
        ("sim.arena_radius=-1", "sim.arena_radius"),
        ("sim.sensor_range=0", "sim.sensor_range"),
        ("sim.n_robots=0", "sim.n_robots"),
        ("sim.p_turn=1.5", "sim.p_turn"),
        ("sim.target_max_speed=0.5", "sim.target_max_speed"),
        ("policy.p_change=2", "policy.p_change"),
        ("experiment.n_steps=0", "experiment.n_steps"),
        ("experiment.n_runs=1.5", "experiment.n_runs"),
        ("seed=-3", "seed"),
        ("aggregator.reduction=median", "aggregator.reduction"),
    ],
)
def test_bad_values_name_the_key_and_range(override, key):
    cfg = composed(override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + "="):
        validate(cfg)


def run_app(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lazyq_torch", f"hydra.run.dir={tmp_path}", *overrides],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow  # in the default run: test_config_one_line.py's one-line refusals of out-of-range values
def test_bad_config_exits_nonzero_with_one_line(tmp_path):
    result = run_app(tmp_path, "sim.arena_radius=-2")
    assert result.returncode != 0
    assert "sim.arena_radius=-2" in result.stderr and "must be" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow  # default run: test_config_one_line.py::test_hydras_own_errors_are_one_line, sim.arena_radus=3
def test_misspelled_key_exits_nonzero(tmp_path):
    result = run_app(tmp_path, "sim.arena_radus=3")
    assert result.returncode != 0
    assert "arena_radus" in result.stderr


def tensorboard_tags(log_dir: Path) -> dict[str, set[str]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    return {kind: set(tags.get(kind, [])) for kind in ("scalars", "images", "tensors")}


def test_default_app_end_to_end(tmp_path):
    result = run_app(tmp_path, "experiment.n_runs=3", "experiment.n_steps=40")
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("random", "center_of_gravity", "acmommt"):
        assert name in result.stdout
        assert (tmp_path / f"trajectories_{name}.png").stat().st_size > 0
    with open(tmp_path / "results.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 9 and {r["policy"] for r in rows} == {"random", "center_of_gravity", "acmommt"}
    assert all(0.0 <= float(r["performance"]) <= 1.0 for r in rows)
    assert (tmp_path / "compare.png").stat().st_size > 0
    done = json.loads((tmp_path / "done.json").read_text())
    # by role: the top-level policy is "policy" in every job of a sweep, each baseline "baseline/<name>"
    assert set(done["metrics"]) == {
        "performance/policy",
        "performance/baseline/center_of_gravity",
        "performance/baseline/acmommt",
    }
    tags = tensorboard_tags(tmp_path / "tensorboard")
    assert {"policy/observed_fraction", "baseline/acmommt/count", "baseline/center_of_gravity/reward"} <= tags[
        "scalars"
    ]
    assert "hparam/performance/baseline/acmommt" in tags["scalars"]
    assert "trajectories/policy" in tags["images"]
    assert any(t.startswith("config") for t in tags["tensors"])


def test_fig2_and_fig6_8_end_to_end(tmp_path):
    result = run_app(tmp_path / "fig2", "experiment=fig2", "experiment.n_steps=30")
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "fig2" / "fig2.png").exists() and (tmp_path / "fig2" / "trajectories.csv").exists()

    result = run_app(
        tmp_path / "fig6_8",
        "experiment=fig6_8",
        "experiment.robots=[1,3]",
        "experiment.radii=[1,4]",
        "experiment.n_runs=2",
        "experiment.n_steps=20",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    # its cells ran on worker processes: none forked from this threaded process, nothing leaked
    assert "fork()" not in result.stderr and "leaked" not in result.stderr, result.stderr[-3000:]
    with open(tmp_path / "fig6_8" / "results.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 2 * 2 * 2 * 2  # policies x robots x radii x runs
    assert {(r["n_robots"], r["arena_radius"]) for r in rows} == {
        ("1", "1.0"),
        ("1", "4.0"),
        ("3", "1.0"),
        ("3", "4.0"),
    }
    assert (tmp_path / "fig6_8" / "fig6_8.png").exists()


def test_hparam_keys_do_not_depend_on_the_group_options():
    from lazyq_torch.app import flat_hparams

    # each option of each group, the other group at its first option (every option is seen; the
    # keys come from a fixed list, so a pair cannot differ where its two options do not)
    matchers, policies = options("matcher"), options("policy")
    pairs = [(m, policies[0]) for m in matchers] + [(matchers[0], p) for p in policies[1:]]
    keys = [set(flat_hparams(composed(f"matcher={m}", f"policy={p}"))) for m, p in pairs]
    assert all(k == keys[0] for k in keys)
    assert "matcher.nlist" in keys[0] and "policy.set_size" in keys[0]
