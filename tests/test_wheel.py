"""The wheel, installed as users install it (``pip install .``, no ``-e``), runs from anywhere.

One module-scoped fixture builds the wheel (pip's isolated build, as ``pip install .`` does)
from a copy of the project's files (so nothing is written into the checkout), installs it with
``--no-deps`` into a fresh virtual environment outside the repository, whose dependencies are
this environment's site-packages (a ``.pth`` line: nothing big is downloaded), and every test
runs that environment's ``lazyq`` or ``python`` from an unrelated directory.
"""

from __future__ import annotations

import csv
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROJECT_FILES = ["pyproject.toml", "README.md", "constraints.txt", "lazyq_torch", "conf"]


def _run(args, cwd, env=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the wheel, the venv's bin folder, a working directory outside the repository, env)."""
    base = tmp_path_factory.mktemp("wheel")
    source = base / "src"
    source.mkdir()
    for name in PROJECT_FILES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so"))
        else:
            shutil.copy2(path, source / name)
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", base / "dist", source], cwd=base)
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-3000:]
    (wheel,) = (base / "dist").glob("lazyq_torch-*.whl")

    venv = base / "venv"
    made = _run([sys.executable, "-m", "venv", venv], cwd=base)
    assert made.returncode == 0, made.stderr
    bin_dir = venv / ("Scripts" if os.name == "nt" else "bin")
    python = bin_dir / "python"
    purelib = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=base).stdout.strip()
    # the dependencies: this environment's packages, after the venv's own (the wheel wins)
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *site.getsitepackages()}
    Path(purelib, "_lazyq_test_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    install = _run([python, "-m", "pip", "install", "--no-deps", "--no-index", wheel], cwd=base)
    assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-3000:]
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    # every kernel cache directory private to the test, so the libraries are built from the wheel's C files
    (base / "tmp").mkdir()
    env = {
        **os.environ,
        "LAZYQ_KERNEL_CACHE": str(base / "kernel_cache"),
        "XDG_CACHE_HOME": str(base / "xdg"),
        "TMPDIR": str(base / "tmp"),
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    env.pop("PYTHONPATH", None)
    return wheel, bin_dir, elsewhere, env


def test_the_wheel_holds_the_configs_and_the_c_sources(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = {f"lazyq_torch/conf/{p.relative_to(ROOT / 'conf').as_posix()}" for p in (ROOT / "conf").rglob("*.yaml")}
    assert configs and configs <= names, sorted(configs - names)
    sources = {
        p.relative_to(ROOT).as_posix() for p in (ROOT / "lazyq_torch").rglob("csrc/*") if p.suffix in (".c", ".h")
    }
    assert sources and sources <= names, sorted(sources - names)
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "lazyq_torch").rglob("*.py")}
    assert modules <= names, f"pyproject.toml's package list misses {sorted(modules - names)}"
    assert not any(name.startswith(("tests/", "conf/", "build/")) for name in names)


def test_the_installed_package_is_the_wheel_not_the_checkout(installed):
    _, bin_dir, elsewhere, env = installed
    result = _run(
        [
            bin_dir / "python",
            "-c",
            "import lazyq_torch, lazyq_torch.app as a; print(lazyq_torch.__file__); print(a.CONFIG_DIR)",
        ],
        cwd=elsewhere,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    module, config_dir = result.stdout.split()
    venv = bin_dir.parent
    assert Path(module).is_relative_to(venv) and Path(config_dir).is_relative_to(venv)
    assert (Path(config_dir) / "config.yaml").is_file()


def test_lazyq_help_runs_from_another_directory(installed):
    _, bin_dir, elsewhere, env = installed
    result = _run([bin_dir / "lazyq", "--help"], cwd=elsewhere, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "experiment:" in result.stdout and "fig11" in result.stdout and "matcher:" in result.stdout


def _performance_rows(path: Path) -> list[dict]:
    with open(path / "results.csv") as handle:
        return list(csv.DictReader(handle))


def test_lazyq_and_python_m_run_a_tiny_job_with_the_compiled_kernels(installed):
    _, bin_dir, elsewhere, env = installed
    tiny = ["experiment.n_runs=2", "experiment.n_steps=20", "progress=false"]
    runs = {}
    for name, command in {"lazyq": [bin_dir / "lazyq"], "python -m": [bin_dir / "python", "-m", "lazyq_torch"]}.items():
        out = elsewhere / name.replace(" ", "_")
        result = _run([*command, f"hydra.run.dir={out}", *tiny], cwd=elsewhere, env=env)
        assert result.returncode == 0, result.stderr[-3000:]
        runs[name] = _performance_rows(out)
    assert len(runs["lazyq"]) == 6 and runs["lazyq"] == runs["python -m"]
    # the kernels were compiled from the C files inside the installed package
    built = {path.name.rsplit("_", 1)[0] for path in Path(env["LAZYQ_KERNEL_CACHE"]).glob("*.so")}
    assert "lazyq_cmommt" in built, built


def test_a_multirun_logs_each_job_and_lazyq_collect_gathers_it_from_another_directory(installed):
    """The installed wheel's job logging (conf/hydra/job_logging) and ``lazyq-collect`` script."""
    _, bin_dir, elsewhere, env = installed
    result = _run(
        [bin_dir / "lazyq", "-m", "seed=0,1", "experiment.n_runs=2", "experiment.n_steps=10", "tensorboard=false"],
        cwd=elsewhere,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    sweep = elsewhere / "multirun" / "compare"
    jobs = sorted(p.parent for p in sweep.rglob("done.json"))
    assert len(jobs) == 2
    assert all("outputs in" in (job / "lazyq.log").read_text() for job in jobs)
    collected = _run([bin_dir / "lazyq-collect", "multirun/compare", "--no-plot"], cwd=elsewhere, env=env)
    assert collected.returncode == 0, collected.stderr[-3000:]
    with open(sweep / "collected.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 2 * 3 * 2 and {row["seed"] for row in rows} == {"0", "1"}


def test_a_users_config_directory_adds_options(installed, tmp_path):
    _, bin_dir, elsewhere, env = installed
    mine = tmp_path / "my_conf" / "experiment"
    mine.mkdir(parents=True)
    (mine / "mine.yaml").write_text(
        "# @package _global_\ndefaults:\n  - compare\n\nexperiment:\n  name: mine\n  n_runs: 2\n  n_steps: 10\n"
    )
    out = tmp_path / "run"
    result = _run(
        [
            bin_dir / "lazyq",
            "--config-dir",
            tmp_path / "my_conf",
            "experiment=mine",
            f"hydra.run.dir={out}",
            "progress=false",
        ],
        cwd=elsewhere,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert '"experiment": "mine"' in (out / "done.json").read_text()
    assert len(_performance_rows(out)) == 6


def test_a_checkout_that_is_not_installed_runs_from_its_conf_folder(tmp_path):
    """``PYTHONPATH=checkout python -m lazyq_torch``: no package lazyq_torch.conf (python -S: no
    .pth, so no editable finder); the app reads the checkout's conf/ folder instead."""
    purelib = sysconfig.get_paths()["purelib"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), purelib])}
    probe = _run(
        [sys.executable, "-S", "-c", "import lazyq_torch.app as a; print(a.CONFIG_PATH)"], cwd=tmp_path, env=env
    )
    assert probe.returncode == 0, probe.stderr[-3000:]
    assert probe.stdout.strip() == str(ROOT / "conf")
    result = _run([sys.executable, "-S", "-m", "lazyq_torch", "--help"], cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "fig11" in result.stdout
