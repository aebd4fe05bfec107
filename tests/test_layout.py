"""The package's layering: which packages may import which, no import circle, no C in Python.

* the ground floor (``lazyq_torch.native``, ``checks``, ``hashing``, ``files``) imports nothing else of the
  package;
* ``lazyq_torch.matchers`` and ``lazyq_torch.aggregators`` import nothing from the simulator, the
  policies or the lazy-Q decision (any learner can reuse them);
* ``lazyq_torch.sim`` imports nothing from the matchers.

Each module is imported in a fresh interpreter and ``sys.modules`` is inspected afterwards, so
indirect imports count too. The compiled kernels live in ``.c`` / ``.h`` files next to the code
they serve, never in Python strings.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import lazyq_torch

PACKAGE = Path(lazyq_torch.__file__).resolve().parent
ROOT = PACKAGE.parent

GROUND_FLOOR = ["lazyq_torch.native", "lazyq_torch.checks", "lazyq_torch.hashing", "lazyq_torch.files"]


def modules_of(name: str) -> list[str]:
    """The dotted names of a package and every module in it (or of a single module)."""
    path = ROOT.joinpath(*name.split("."))
    if path.with_suffix(".py").is_file():
        return [name]
    return sorted(name if file.stem == "__init__" else f"{name}.{file.stem}" for file in path.glob("*.py"))


FORBIDDEN = {
    **{
        module: [
            "lazyq_torch.matchers",
            "lazyq_torch.sim",
            "lazyq_torch.policies",
            "lazyq_torch.lazy",
            "lazyq_torch.memory",
            "lazyq_torch.aggregators",
            "lazyq_torch.experiments",
        ]
        for module in GROUND_FLOOR
    },
    **{
        module: ["lazyq_torch.sim", "lazyq_torch.policies", "lazyq_torch.lazy"]
        for module in modules_of("lazyq_torch.matchers") + modules_of("lazyq_torch.aggregators")
    },
    **{module: ["lazyq_torch.matchers"] for module in modules_of("lazyq_torch.sim")},
}
"""For each module, the packages it must not pull in (directly or not)."""


# One fresh interpreter imports the third-party packages once (none of lazyq_torch), then forks a
# child per module: each child imports its module and reports sys.modules, as a fresh interpreter
# would (the parent holds no module of the package), at a fraction of 19 interpreter starts.
_IMPORTER = """
import json, os, sys
import numpy, torch
assert not [name for name in sys.modules if name.startswith("lazyq_torch")]
for module in sys.argv[1:]:
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read)
        try:
            __import__(module)
            report = {"module": module, "loaded": sorted(sys.modules)}
        except BaseException as err:
            report = {"module": module, "error": repr(err)}
        with os.fdopen(write, "w") as out:
            json.dump(report, out)
        os._exit(0)
    os.close(write)
    with os.fdopen(read) as source:
        print(source.read(), flush=True)
    os.waitpid(pid, 0)
"""


@pytest.fixture(scope="module")
def imports() -> dict[str, dict]:
    """For each module of FORBIDDEN: ``sys.modules`` of a fresh interpreter after ``import module``."""
    result = subprocess.run(
        [sys.executable, "-c", _IMPORTER, *sorted(FORBIDDEN)], capture_output=True, text=True, cwd=ROOT, timeout=600
    )
    assert result.returncode == 0, result.stderr
    reports = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    return {report["module"]: report for report in reports}


@pytest.mark.parametrize("module", sorted(FORBIDDEN))
def test_module_imports_only_what_its_layer_allows(module, imports):
    report = imports[module]
    assert "error" not in report, report.get("error")
    loaded = report["loaded"]
    assert module in loaded
    pulled = [
        name for name in loaded for banned in FORBIDDEN[module] if name == banned or name.startswith(banned + ".")
    ]
    assert not pulled, f"{module} pulls in {pulled}"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _import_graph() -> dict[str, set[str]]:
    """The package's imports, at module level or deferred inside functions: module -> modules it runs.

    ``from a.b import c`` runs ``a.b.c`` when that is a module, else ``a.b``; importing a module
    runs its packages' ``__init__`` too, except the importer's own packages (already running).
    """
    graph: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        source = _module_name(path)
        is_package = path.name == "__init__.py"
        own = {".".join(source.split(".")[:i]) for i in range(1, source.count(".") + 2)}
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = source.split(".")[: len(source.split(".")) - node.level + (1 if is_package else 0)]
                    base = ".".join(anchor + ([base] if base else []))
                names = [f"{base}.{alias.name}" if _is_module(f"{base}.{alias.name}") else base for alias in node.names]
            else:
                continue
            for name in names:
                if not (name == "lazyq_torch" or name.startswith("lazyq_torch.")):
                    continue
                parts = name.split(".")
                targets.update(
                    prefix
                    for prefix in (".".join(parts[:i]) for i in range(1, len(parts) + 1))
                    if prefix not in own and _is_module(prefix)
                )
        graph[source] = targets - {source}
    return graph


def test_no_import_circle():
    graph = _import_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                cycle = path[path.index(target) :] + [target]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


C_MARKERS = ("#include <", '#include "', "#if defined(", "__m512", "int64_t lq_")


def test_no_c_source_in_python_files():
    offenders = [
        f"{path.relative_to(ROOT)}: {marker!r}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for marker in C_MARKERS
        if marker in path.read_text()
    ]
    assert not offenders, offenders


def test_every_kernel_is_a_c_file_next_to_its_package():
    sources = {path.relative_to(PACKAGE).as_posix() for path in PACKAGE.rglob("csrc/*") if path.suffix in (".c", ".h")}
    assert {
        "csrc/lazyq_simd.h",
        "csrc/hash.c",
        "matchers/csrc/knn.c",
        "matchers/csrc/knn.h",
        "matchers/csrc/ivf.c",
        "sim/csrc/cmommt.c",
        "lazy/csrc/decision.c",
    } <= sources
