"""Every figure notebook runs top to bottom on its small setting.

``LAZYQ_RESULTS`` points each notebook at an empty directory, so it runs the small setting of
its experiment through ``python -m lazyq_torch`` (a few seconds to ~15 s on 2 cores, plus the
kernel's start-up) and writes it to ``$LAZYQ_SMALL_RUN`` (without it, a new temporary directory:
a notebook never writes beside its results). Notebooks are committed without outputs; this test
checks that too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
FIGURES = ["fig2", "fig3", "fig4", "fig6_8", "fig9", "fig10", "fig11", "beyond"]
#: Tinier than each notebook's own SMALL_OVERRIDES, injected after its parameters cell (as papermill
#: does): every code path runs, in a few seconds of experiment per notebook.
TINY = {
    "fig2": ["experiment.n_steps=60"],
    "fig3": ["experiment.memory_size=400", "experiment.set_sizes=[1,2,3,4,5]"],
    "fig4": ["experiment.memory_sizes=[300,600]", "experiment.set_sizes=[1,2,3,4,5]"],
    "fig6_8": ["experiment.robots=[1,4]", "experiment.radii=[1,3,5]", "experiment.n_runs=1", "experiment.n_steps=30"],
    "fig9": [
        "experiment.memory_sizes=[50,100]",
        "experiment.n_runs=3",
        "experiment.n_runs_lazy=2",
        "experiment.n_steps=40",
    ],
    "fig10": ["experiment.n_steps=40", "memory.n_steps=200"],
    "fig11": ["experiment.robots=[1,4]", "experiment.radii=[1,3,5]", "experiment.n_runs=1", "experiment.n_steps=30"],
    "beyond": [
        "experiment.fig9.n_runs=2",
        "experiment.fig9.n_runs_baselines=2",
        "experiment.fig9.n_steps=10",
        "experiment.fig9.memory_size=60",
        "experiment.fig11.robots=[2]",
        "experiment.fig11.radii=[2,4]",
        "experiment.fig11.n_runs=2",
        "experiment.fig11.n_steps=10",
        "experiment.fig11.memories.cooperative.n_steps=20",
        "experiment.fig11.memories.collective.n_steps=60",
    ],
}
#: Seconds one notebook may take (kernel start-up, the experiment's start-up and run, plots), and
#: one cell; generous because the 2 cores are shared (a loaded machine runs this 2-3x slower).
NOTEBOOK_TIMEOUT = 300
CELL_TIMEOUT = 240


def with_tiny_setting(nb, figure):
    """Insert ``SMALL_OVERRIDES = TINY[figure]`` right after the parameters cell."""
    index = next(i for i, cell in enumerate(nb.cells) if "parameters" in cell.metadata.get("tags", []))
    injected = nbformat.v4.new_code_cell(f"SMALL_OVERRIDES = {TINY[figure]!r}")
    injected.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(index + 1, injected)
    return nb


def test_every_figure_has_a_notebook():
    assert set(FIGURES) <= {p.stem for p in NOTEBOOKS.glob("*.ipynb")}


@pytest.mark.parametrize("figure", FIGURES)
def test_notebook_is_committed_without_outputs(figure):
    nb = nbformat.read(NOTEBOOKS / f"{figure}.ipynb", as_version=4)
    nbformat.validate(nb)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert all(not cell.outputs and cell.execution_count is None for cell in code)
    parameters = [cell for cell in code if "parameters" in cell.metadata.get("tags", [])]
    assert len(parameters) == 1
    assert f'os.environ.get("LAZYQ_RESULTS", "../results/{figure}")' in parameters[0].source


def outputs_text(nb) -> str:
    parts = []
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            if output.get("output_type") == "stream":
                parts.append(output.get("text", ""))
            elif "data" in output:
                parts.append(output["data"].get("text/markdown", "") or output["data"].get("text/plain", ""))
    return "\n".join(parts)


# Two notebooks in the default run (the CI budget): fig9 here, fig2 in the test without
# LAZYQ_SMALL_RUN below (the same checks of its run); every notebook with -m slow.
@pytest.mark.parametrize("figure", [f if f == "fig9" else pytest.param(f, marks=pytest.mark.slow) for f in FIGURES])
def test_notebook_runs_its_small_setting(figure, tmp_path, monkeypatch):
    results = tmp_path / figure
    results.mkdir()
    monkeypatch.setenv("LAZYQ_RESULTS", str(results))
    monkeypatch.setenv("LAZYQ_SMALL_RUN", str(tmp_path / f"{figure}_small"))
    monkeypatch.setenv("LAZYQ_RESULTS_FIG6_8", str(tmp_path / "no_fig6_8"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = with_tiny_setting(nbformat.read(NOTEBOOKS / f"{figure}.ipynb", as_version=4), figure)
    client = nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    start = time.perf_counter()
    client.execute()
    seconds = time.perf_counter() - start
    assert seconds < NOTEBOOK_TIMEOUT, f"{figure}.ipynb took {seconds:.0f} s"

    assert not any(results.iterdir()), "the small run must not write into RESULTS"
    check_small_run(nb, tmp_path / f"{figure}_small", figure)


def check_small_run(nb, small: Path, figure: str) -> None:
    """The executed notebook ``nb`` ran its small setting into ``small``: its figure, its checks, its plots."""
    done = json.loads((small / "done.json").read_text())
    assert done["experiment"] == figure
    text = outputs_text(nb)
    if figure == "beyond":  # a study, not a figure of the paper: its verdict is about the targets
        assert (small / "beyond_fig9.png").stat().st_size > 0 and (small / "beyond_fig11.png").stat().st_size > 0
        assert "above center-of-gravity" in text and "cooperative beats its collective" in text
        assert "a reduced setting" in text
    else:
        assert (small / f"{figure}.png").stat().st_size > 0
        assert "checks reproduce" in text
        assert "a reduced setting" in text or "default (paper-scale)" in text
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert images, "the notebook shows no figure"


@pytest.mark.parametrize("figure", FIGURES + ["fidelity"])
def test_notebook_writes_its_small_run_in_a_folder_of_its_own(figure):
    """The small run's directory is $LAZYQ_SMALL_RUN or a new temporary one, never derived from RESULTS
    (which defaults to ../results/<figure>, beside the notebook's folder)."""
    nb = nbformat.read(NOTEBOOKS / f"{figure}.ipynb", as_version=4)
    source = "\n".join(cell.source for cell in nb.cells if cell.cell_type == "code")
    assert 'SMALL_RUN = os.environ.get("LAZYQ_SMALL_RUN")' in source
    assert 'tempfile.mkdtemp(prefix=f"lazyq-{EXPERIMENT}-small-")' in source
    assert "results.with_name" not in source and '_small")' not in source


def test_a_notebook_without_lazyq_small_run_writes_only_to_a_temporary_directory(tmp_path, monkeypatch):
    """fig2.ipynb with LAZYQ_RESULTS in a folder of its own and no LAZYQ_SMALL_RUN: the small run
    lands in the temporary directory ($TMPDIR), nothing beside the results folder."""
    results_root = tmp_path / "results"
    (results_root / "fig2").mkdir(parents=True)
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("LAZYQ_RESULTS", str(results_root / "fig2"))
    monkeypatch.delenv("LAZYQ_SMALL_RUN", raising=False)
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = with_tiny_setting(nbformat.read(NOTEBOOKS / "fig2.ipynb", as_version=4), "fig2")
    start = time.perf_counter()
    nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    ).execute()
    seconds = time.perf_counter() - start
    assert seconds < NOTEBOOK_TIMEOUT, f"fig2.ipynb took {seconds:.0f} s"
    assert [p.name for p in results_root.iterdir()] == ["fig2"] and not any((results_root / "fig2").iterdir())
    runs = list(temp.glob("lazyq-fig2-small-*"))
    assert len(runs) == 1 and json.loads((runs[0] / "done.json").read_text())["experiment"] == "fig2"
    check_small_run(nb, runs[0], "fig2")  # what test_notebook_runs_its_small_setting checks of the others
