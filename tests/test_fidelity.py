"""experiment=fidelity: the verdict and interval logic (lazyq_torch.stats), the readings and their
parts, the sensor encodings and rotation range it sweeps, the gathered table, the entry module's
public names, and a tiny multirun through the real app."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.config import ConfigError, validate
from lazyq_torch.experiments.common import Context
from lazyq_torch.experiments import fidelity
from lazyq_torch.experiments.fidelity import gather, planned_parts, reading_choices
from lazyq_torch.lazy.transforms import encode_situations
from lazyq_torch.memory import explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT
from lazyq_torch.stats import bootstrap_std_difference, slope_interval, t_interval, verdict

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=["experiment=fidelity", *overrides])


# ------------------------------------------------------------------------------ verdicts
@pytest.mark.parametrize(
    "low, high, direction, expected",
    [
        (0.01, 0.2, "greater", "yes"),
        (-0.2, -0.01, "greater", "no"),
        (-0.1, 0.1, "greater", "unresolved"),
        (0.0, 0.1, "greater", "unresolved"),  # touching 0 is not above it
        (-0.2, -0.01, "less", "yes"),
        (0.01, 0.2, "less", "no"),
        (-0.1, 0.1, "less", "unresolved"),
        (-0.1, 0.1, "equal", "yes"),
        (0.0, 0.1, "equal", "yes"),
        (0.01, 0.2, "equal", "no"),
        (-0.2, -0.01, "equal", "no"),
        (float("nan"), float("nan"), "greater", "unresolved"),
        (float("nan"), float("nan"), "equal", "unresolved"),
    ],
)
def test_verdict_reads_the_interval_against_the_papers_direction(low, high, direction, expected):
    assert verdict(low, high, direction) == expected


def test_verdict_refuses_an_unknown_direction_and_a_reversed_interval():
    with pytest.raises(ValueError, match="direction"):
        verdict(0.0, 1.0, "bigger")
    with pytest.raises(ValueError, match="low > high"):
        verdict(1.0, 0.0, "greater")


def test_t_interval_is_the_students_t_interval():
    mean, low, high, n = t_interval([1.0, 2.0, 3.0])
    assert (mean, n) == (2.0, 3)
    assert high - mean == pytest.approx(4.303 * 1.0 / math.sqrt(3))  # t(2) = 4.303, std = 1
    assert mean - low == pytest.approx(high - mean)


def test_slope_interval_of_a_line_is_exact_and_of_noisy_points_holds_the_slope():
    slope, low, high, n = slope_interval([0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 5.0, 7.0])
    assert (slope, n) == (2.0, 4) and low == pytest.approx(2.0) and high == pytest.approx(2.0)
    noise = [0.3, -0.2, 0.1, -0.4, 0.2, 0.0]
    x = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    slope, low, high, _ = slope_interval(x, [-0.5 * a + e for a, e in zip(x, noise)])
    assert low < -0.5 < high and high < 0  # a decreasing trend, resolved
    assert verdict(low, high, "less") == "yes"


def test_slope_interval_of_two_points_has_no_interval():
    slope, low, high, n = slope_interval([1.0, 2.0], [0.0, 1.0])
    assert slope == 1.0 and math.isnan(low) and math.isnan(high)
    assert verdict(low, high, "greater") == "unresolved"


def test_bootstrap_std_difference_is_zero_for_a_shift_and_positive_for_a_stretch():
    first = [0.1, 0.4, 0.35, 0.2, 0.5, 0.3, 0.45, 0.15]
    value, low, high, n = bootstrap_std_difference(first, [v + 0.2 for v in first], 500, seed=0)
    assert n == 8 and abs(value) < 1e-9 and abs(low) < 1e-9 and abs(high) < 1e-9
    value, low, high, _ = bootstrap_std_difference(first, [3 * v for v in first], 500, seed=0)
    assert value > 0 and low > 0  # tripled spread: the larger one really is more variable
    assert verdict(low, high, "less") == "no"


def test_the_statistics_import_without_torch():
    # lazyq-collect summarizes tidy rows with lazyq_torch.stats on a machine without torch: the
    # bootstrap (which needs torch) imports it when called, not when the module is imported.
    code = "import sys, lazyq_torch.stats; print('torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parent.parent,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_the_entry_module_exports_the_names_of_its_parts():
    # The notebook, the config (runner, callback) and these tests use lazyq_torch.experiments.fidelity;
    # each public name is the object of the module that defines it.
    from lazyq_torch import stats
    from lazyq_torch.experiments import fidelity_claims, fidelity_parts, fidelity_report

    homes = {
        name: module
        for module in (stats, fidelity_claims, fidelity_parts, fidelity_report)
        for name in dir(module)
        if not name.startswith("_")
    }
    for name in fidelity.__all__:
        assert hasattr(fidelity, name), name
        if name in homes:
            assert getattr(fidelity, name) is getattr(homes[name], name), name
    for name in (
        "run",
        "GatherTable",
        "main",
        "load_jobs",
        "table",
        "map_figure",
        "claim_figure",
        "CLAIMS",
        "VERDICTS",
        "encode_memory",
        "EncodedPolicy",
    ):
        assert name in fidelity.__all__, name


# ------------------------------------------------------------------------------ encodings and rotation range
def test_encodings_of_a_sector():
    proximity = torch.tensor([0.0, 0.25, 0.9, 1.0])
    assert encode_situations(proximity, "proximity") is proximity
    assert encode_situations(proximity, "distance").tolist() == pytest.approx([1.0, 0.75, 0.1, 0.0])
    assert encode_situations(proximity, "distance_zero").tolist() == pytest.approx([0.0, 0.75, 0.1, 0.0])
    with pytest.raises(ValueError, match="sensor_encoding"):
        encode_situations(proximity, "sonar")


@pytest.fixture(scope="module")
def small_memory():
    return explore(CMOMMT(1, 1, 15, arena_radius=1.5, static_targets=True, seed=3), RandomPolicy(0.05), 300)


@pytest.mark.parametrize("device", DEVICES)
def test_the_distance_encoding_decides_exactly_as_proximity_and_distance_zero_differs(small_memory, device):
    # L1 is invariant under x -> 1 - x: the "distance" reading cannot change a decision.
    memory = small_memory.to(device)
    queries = CMOMMT(4, 5, 10, arena_radius=1.5, seed=9, device=device).reset().reshape(-1, memory.dim)
    actions = {}
    for encoding in ("proximity", "distance", "distance_zero"):
        policy = LazyQPolicy(fidelity.encode_memory(memory, encoding), matcher="cdist", seed=0)
        if encoding != "proximity":
            policy = fidelity.EncodedPolicy(policy, encoding)
        actions[encoding] = policy.act(queries)
        assert actions[encoding].device.type == device
    assert torch.equal(actions["proximity"], actions["distance"])
    assert not torch.equal(actions["proximity"], actions["distance_zero"])


@pytest.mark.parametrize("device", DEVICES)
def test_random_policy_rotation_range(device):
    situations = torch.zeros(2000, 32, device=device)
    default, full = RandomPolicy(1.0, seed=4), RandomPolicy(1.0, seed=4, max_rotation=1.0)
    assert torch.equal(default.act(situations), full.act(situations))  # the default draws are unchanged
    quarter = RandomPolicy(1.0, seed=4, max_rotation=0.25).act(situations)
    assert quarter.device.type == device
    assert float(quarter[:, 0].abs().max()) <= 0.25 and float(quarter[:, 0].abs().max()) > 0.2
    assert torch.equal(quarter[:, 1], RandomPolicy(1.0, seed=4).act(situations)[:, 1])
    with pytest.raises(ValueError, match="max_rotation"):
        RandomPolicy(1.0, max_rotation=1.5)


# ------------------------------------------------------------------------------ config values
@pytest.mark.parametrize(
    "override, key",
    [
        ("experiment.choices.max_rotation=2", "experiment.choices.max_rotation"),
        ("experiment.choices.sensor_encoding=sonar", "experiment.choices.sensor_encoding"),
        ("experiment.choices.explore_arena_radius=0", "experiment.choices.explore_arena_radius"),
        ("experiment.choices.team_arena_radius=-1", "experiment.choices.team_arena_radius"),
        ("experiment.readings.arena_2.explore_arena_radius=-2", "experiment.readings.arena_2.explore_arena_radius"),
        ("experiment.readings.K_5.n_candidates=0", "experiment.readings.K_5.n_candidates"),
        ("experiment.choices.n_targets_min=30", "experiment.choices.n_targets_min"),
        ("experiment.fig3.n_memories=1", "experiment.fig3.n_memories"),
        ("experiment.n_bootstrap=5", "experiment.n_bootstrap"),
    ],
)
def test_bad_choices_name_the_key_and_range(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + "="):
        validate(composed(override))


def test_an_unknown_reading_or_a_reading_of_an_unknown_choice_is_refused():
    with pytest.raises(ConfigError, match=r"experiment\.reading='sonar' is not allowed: must be one of base, "):
        reading_choices(composed("experiment.reading=sonar").experiment)
    with pytest.raises(ConfigError, match=r"experiment\.readings\.mine='arena' .*a key of experiment\.choices"):
        reading_choices(composed("+experiment.readings.mine.arena=2").experiment)


@pytest.mark.parametrize(
    "reading, runs",
    [
        ("base", ["fig9", "fig3", "fig4", "fig11"]),
        ("arena_2", ["fig9", "fig3"]),  # the single-robot memory only
        ("team_arena_2", ["fig11"]),  # the team memory only
        ("k_1", ["fig9", "fig11"]),  # the rule, not the coherence analysis
        ("w_4", ["fig9", "fig3", "fig11"]),  # w enters the coherence's key space too
        ("speed_25", ["fig9", "fig11"]),  # the worlds (the Fig. 3 explorations' targets are static)
        ("cog_full_speed", ["fig9"]),  # a baseline of Fig. 9
        ("cog_wander_redraw", ["fig9"]),
        ("acmommt_shared_double", ["fig9"]),
    ],
)
def test_each_reading_runs_the_parts_that_use_its_choices(reading, runs):
    exp = composed(f"experiment.reading={reading}").experiment
    parts, skipped = planned_parts(exp, *reading_choices(exp))
    assert parts == runs
    assert set(parts) | set(skipped) == {"fig9", "fig3", "fig4", "fig11"}


def test_the_target_speed_enters_fig3_when_its_explorations_move_their_targets():
    exp = composed(
        "+experiment.readings.mine.target_speed_ratio=0.25",
        "+experiment.readings.mine.explore_static_targets=false",
        "experiment.reading=mine",
    ).experiment
    assert planned_parts(exp, *reading_choices(exp))[0] == ["fig9", "fig3", "fig11"]
    exp = composed("experiment.choices.explore_static_targets=false", "experiment.reading=speed_25").experiment
    assert planned_parts(exp, *reading_choices(exp))[0] == ["fig9", "fig3", "fig11"]


@pytest.mark.parametrize(
    "override, key",
    [
        ("experiment.choices.target_speed_ratio=1.5", "experiment.choices.target_speed_ratio"),
        ("experiment.readings.speed_25.target_speed_ratio=-0.25", "experiment.readings.speed_25.target_speed_ratio"),
        ("experiment.readings.cog_full_speed.cog_approach=fast", "experiment.readings.cog_full_speed.cog_approach"),
        ("experiment.choices.cog_wander_p_change=2", "experiment.choices.cog_wander_p_change"),
        ("experiment.choices.acmommt_robot_weight=-1", "experiment.choices.acmommt_robot_weight"),
        (
            "experiment.readings.acmommt_shared_double.acmommt_shared_target_weight=1.5",
            "experiment.readings.acmommt_shared_double.acmommt_shared_target_weight",
        ),
    ],
)
def test_bad_world_and_baseline_choices_name_the_key_and_range(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + "=.* is not allowed: must be "):
        reading_choices(composed(override).experiment)


def context(*overrides: str) -> Context:
    return Context(cfg=composed(*overrides), out_dir=Path("."), device=torch.device("cpu"))


def test_the_default_reading_is_the_configured_world_and_baselines():
    ctx = context()
    base, _ = reading_choices(ctx.exp)
    fidelity.check_configured(ctx, base)
    assert fidelity.target_speed(ctx, base) == 0.075 == float(ctx.cfg.sim.target_max_speed)  # exactly, not 0.75 * 0.1
    assert fidelity.baseline_node(ctx, "acmommt", base) == ctx.exp.policies.acmommt
    assert fidelity.baseline_node(ctx, "center_of_gravity", base) == {
        **ctx.exp.policies.center_of_gravity,
        "approach": "centroid",
    }


@pytest.mark.parametrize(
    "override, key",
    [
        ("sim.target_max_speed=0.05", "sim.target_max_speed"),
        ("experiment.policies.acmommt.robot_weight=2", "experiment.policies.acmommt.robot_weight"),
        (
            "+experiment.policies.center_of_gravity.approach=full_speed",
            "experiment.policies.center_of_gravity.approach",
        ),
    ],
)
def test_a_world_or_baseline_set_around_the_choices_is_refused(override, key):
    ctx = context(override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + "=.* with experiment=fidelity"):
        fidelity.check_configured(ctx, reading_choices(ctx.exp)[0])


def test_the_readings_reach_the_world_and_the_baselines():
    from hydra.utils import instantiate

    ctx = context()

    def cog(choices):
        return instantiate(fidelity.baseline_node(ctx, "center_of_gravity", choices))

    def acmommt(choices):
        return instantiate(fidelity.baseline_node(ctx, "acmommt", choices))

    for reading, check in (
        ("speed_100", lambda choices: fidelity.target_speed(ctx, choices) == 0.1),
        ("speed_25", lambda choices: fidelity.single_robot_node(ctx, choices).sim.target_max_speed == 0.025),
        ("cog_full_speed", lambda choices: cog(choices).approach == "full_speed"),
        ("cog_wander_redraw", lambda choices: cog(choices).wander.p_change == 1.0),
        ("acmommt_robot_half", lambda choices: acmommt(choices).robot_weight == 0.5),
        ("acmommt_shared_double", lambda choices: acmommt(choices).shared_target_weight == 0.2),
    ):
        exp = composed(f"experiment.reading={reading}").experiment
        assert check(reading_choices(exp)[1]), reading


def test_skip_unaffected_false_runs_every_part_but_fig4():
    exp = composed("experiment.reading=team_arena_2", "experiment.skip_unaffected=false").experiment
    parts, skipped = planned_parts(exp, *reading_choices(exp))
    assert parts == ["fig9", "fig3", "fig11"] and list(skipped) == ["fig4"]


# ------------------------------------------------------------------------------ the gathered table
def fake_job(root: Path, reading: str, changed: dict, claims: list[dict], skipped: dict) -> None:
    job = root / reading
    job.mkdir(parents=True)
    (job / "reading.json").write_text(
        json.dumps(
            {"reading": reading, "changed": changed, "choices": changed, "parts": [], "skipped": skipped, "seconds": {}}
        )
    )
    with open(job / "claims.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["claim", "value", "low", "high", "n", "verdict", "detail"])
        writer.writeheader()
        writer.writerows(claims)


def test_gather_decides_each_cell_from_its_interval_and_marks_unaffected_readings(tmp_path):
    fake_job(
        tmp_path,
        "base",
        {},
        [
            {
                "claim": "lazy_vs_center_of_gravity",
                "value": -0.08,
                "low": -0.12,
                "high": -0.04,
                "n": 20,
                "verdict": "yes",
                "detail": "",
            },  # a stale verdict in a job's file is not trusted: recomputed
            {"claim": "null_region", "value": 0.2, "low": 0.15, "high": 0.25, "n": 4, "verdict": "", "detail": ""},
            {"claim": "awareness", "value": 0.2, "low": 0.1, "high": 0.3, "n": 20, "verdict": "", "detail": ""},
        ],
        {},
    )
    fake_job(
        tmp_path,
        "k_1",
        {"set_size": 1},
        [
            {
                "claim": "lazy_vs_center_of_gravity",
                "value": 0.01,
                "low": -0.03,
                "high": 0.05,
                "n": 20,
                "verdict": "",
                "detail": "",
            },
        ],
        {"fig3": "not affected by this reading's choices", "fig4": "not in experiment.fig4.readings"},
    )
    rows = gather(tmp_path, tmp_path / "out")
    got = {(r["claim"], r["reading"]): r["reproduces"] for r in rows}
    assert got == {
        ("lazy_vs_center_of_gravity", "base"): "no",
        ("null_region", "base"): "yes",
        ("awareness", "base"): "yes",
        ("lazy_vs_center_of_gravity", "k_1"): "unresolved",
    }
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "| lazy_vs_center_of_gravity (Fig. 9) | no | unresolved |" in summary
    assert "| null_region (Fig. 3) | yes | = base |" in summary  # fig3 does not use k
    assert "| awareness (Fig. 8) | yes | = base |" in summary  # no open choice enters it
    assert "yes under no reading; no under base; unresolved under k_1" in summary
    for name in ("fidelity_map.png", "claim_lazy_vs_center_of_gravity.png", "claim_null_region.png", "results.csv"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert not (tmp_path / "out" / "claim_p_null.png").exists()  # no figure for a claim nobody measured


def test_jobs_are_ordered_by_the_longest_readings_list_their_configs_saved(tmp_path):
    # jobs of an earlier study (a shorter experiment.readings) gathered with those of a newer one
    for reading, readings in (
        ("a_old", ["base", "a_old"]),
        ("base", ["base", "a_old"]),
        ("z_new", ["base", "z_new", "a_old"]),
    ):
        fake_job(tmp_path, reading, {}, [], {})
        (tmp_path / reading / ".hydra").mkdir()
        (tmp_path / reading / ".hydra" / "config.yaml").write_text(
            "experiment:\n  readings:\n" + "".join(f"    {name}: {{}}\n" for name in readings)
        )
    assert [job["reading"] for job in fidelity.load_jobs(tmp_path)] == ["base", "z_new", "a_old"]


def test_gather_of_a_directory_without_jobs_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="no fidelity job"):
        gather(tmp_path)
    assert fidelity.main([str(tmp_path)]) == 2


# ------------------------------------------------------------------------------ the app, end to end
TINY = [
    "experiment.fig9.n_runs=3",
    "experiment.fig9.n_steps=40",
    "experiment.fig9.memory_sizes=[40,80]",
    "experiment.fig3.memory_size=300",
    "experiment.fig3.n_memories=2",
    "experiment.fig4.memory_sizes=[150,300,600]",
    "experiment.fig4.n_replicates=1",
    "experiment.fig11.robots=[2]",
    "experiment.fig11.radii=[2,3]",
    "experiment.fig11.n_runs=2",
    "experiment.fig11.n_steps=30",
    "tensorboard=false",
    "hydra.sweep.subdir=${experiment.reading}",
]


def test_a_tiny_multirun_of_two_readings_through_the_app(tmp_path):
    sweep = tmp_path / "sweep"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "-m",
            "experiment=fidelity",
            f"hydra.sweep.dir={sweep}",
            "experiment.reading=base,k_1,cog_full_speed",
            *TINY,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "(claim, reading) values in" in result.stdout
    rows = list(csv.DictReader(open(sweep / "results.csv")))
    base = {r["claim"] for r in rows if r["reading"] == "base"}
    assert base == {claim.name for claim in fidelity.CLAIMS}  # every claim measured under base
    k_1 = {r["claim"] for r in rows if r["reading"] == "k_1"}
    assert k_1 == {c.name for c in fidelity.CLAIMS if c.part in ("fig9", "fig11")} - {"awareness"}
    for row in rows:
        assert row["reproduces"] == verdict(float(row["low"]), float(row["high"]), row["direction"])
    assert json.loads((sweep / "k_1" / "reading.json").read_text())["skipped"] == {
        "fig3": "not affected by this reading's choices",
        "fig4": "not in experiment.fig4.readings",
    }
    # derive_seed=false: both readings were tested on the same worlds (same baseline runs)
    baselines = [
        [
            r
            for r in csv.DictReader(open(sweep / job / "fig9_runs.csv"))
            if r["policy"] != "lazy_q_80" and not r["policy"].startswith("lazy")
        ]
        for job in ("base", "k_1")
    ]
    assert baselines[0] == baselines[1] and len(baselines[0]) == 9
    # a baseline's reading changes that baseline only, and measures the awareness claim again
    runs = {
        job: {(r["policy"], r["run"]): r["performance"] for r in csv.DictReader(open(sweep / job / "fig9_runs.csv"))}
        for job in ("base", "cog_full_speed")
    }
    changed = {key[0] for key in runs["base"] if runs["base"][key] != runs["cog_full_speed"][key]}
    assert changed == {"center_of_gravity"}
    full_speed = {r["claim"] for r in rows if r["reading"] == "cog_full_speed"}
    assert full_speed == {c.name for c in fidelity.CLAIMS if c.part == "fig9"}
    for name in ("summary.md", "fidelity_map.png", "claim_cooperative_vs_collective.png"):
        assert (sweep / name).stat().st_size > 0
    assert (sweep / "base" / "done.json").exists() and (sweep / "k_1" / "done.json").exists()


@pytest.mark.slow
def test_the_notebook_runs_its_small_setting(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    notebooks = Path(__file__).resolve().parent.parent / "notebooks"
    nb = nbformat.read(notebooks / "fidelity.ipynb", as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert all(not cell.outputs and cell.execution_count is None for cell in code)  # committed without outputs
    results = tmp_path / "fidelity"
    results.mkdir()
    monkeypatch.setenv("LAZYQ_RESULTS", str(results))
    monkeypatch.setenv("LAZYQ_SMALL_RUN", str(tmp_path / "fidelity_small"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(notebooks)}}
    ).execute()
    assert (tmp_path / "fidelity_small" / "results.csv").exists() and not any(results.iterdir())
    text = "\n".join(
        o.get("text", "") or o.get("data", {}).get("text/markdown", "")
        for cell in nb.cells
        for o in cell.get("outputs", [])
    )
    assert "checks reproduce under at least one reading" in text and "a reduced setting" in text
    assert any("image/png" in o.get("data", {}) for cell in nb.cells for o in cell.get("outputs", []))
