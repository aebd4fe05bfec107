"""The documentation: the site builds strictly, and nothing points to a file that is not in the repository.

* ``mkdocs build --strict`` (the pages of docs/ and the API reference from the docstrings);
* every relative link and image of README.md and docs/**/*.md, and every repository path
  written in backticks there, exists (links to a heading of a Markdown file: that heading too);
* every ``docs/...`` path and every ``*.md`` file named in the code, configs, notebooks,
  examples and benchmarks exists, every "docs/design.md §N" names a section of it, and no file
  refers to the design file of the project's founding, which is not in the repository.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

MARKDOWN_PAGES = ["README.md", "docs/**/*.md"]
CODE_FILES = [
    "lazyq_torch/**/*.py",
    "lazyq_torch/**/*.c",
    "lazyq_torch/**/*.h",
    "conf/**/*.yaml",
    "examples/*.py",
    "benchmarks/*.py",
    "notebooks/*.ipynb",
    "tests/*.py",
]
TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".ipynb", ".c", ".h", ".sh", ".toml", ".txt", ""}

# The founding design file's name, spelled so that this file does not match itself.
FOUNDING = "DESIGN"
FOUNDING_REFERENCE = re.compile(rf"\b{FOUNDING}(\.md\b|\s*§|\s+section\b)")
MARKDOWN_LINK = re.compile(r"!?\[[^\]]*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
BACKTICKED = re.compile(r"`([^`\s]+)`")
DOCS_PATH = re.compile(r"(?<![\w/.-])docs/[\w./-]*[\w/]")
MD_NAME = re.compile(r"(?<![\w/.-])[\w./-]*\w\.md\b")
DESIGN_SECTIONS = re.compile(r"docs/design\.md((?:,?\s*(?:and\s+)?§\d+(?:\.\d+)?)+)")


@functools.cache
def repo_files() -> frozenset[str]:
    """The repository's files (git's index when this is a checkout, else the files on disk)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60)
        files = [name for name in out.stdout.decode().split("\0") if name]
        if files:
            return frozenset(files)
    except (OSError, subprocess.SubprocessError):
        pass
    return frozenset(str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts)


@functools.cache
def repo_dirs() -> frozenset[str]:
    return frozenset(str(Path(name).parents[i]) for name in repo_files() for i in range(len(Path(name).parents) - 1))


def exists(relative: str) -> bool:
    """Whether ``relative`` (a path from the repository root, maybe with a trailing /) is in it."""
    path = relative.rstrip("/")
    return path in repo_files() or path in repo_dirs()


def files(patterns: list[str]) -> list[Path]:
    found = sorted({p for pattern in patterns for p in ROOT.glob(pattern) if p.is_file()})
    return [p for p in found if str(p.relative_to(ROOT)) in repo_files()]


def text_lines(path: Path) -> list[str]:
    """The lines of a text file; of a notebook, the lines of its cells' sources."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".ipynb":
        cells = json.loads(text).get("cells", [])
        return [line for cell in cells for line in "".join(cell.get("source", [])).splitlines()]
    return text.splitlines()


def slug(heading: str) -> str:
    """The anchor of a Markdown heading, as GitHub and Python-Markdown's toc make it."""
    text = re.sub(r"[^\w\s-]", "", heading.strip().lower())
    return re.sub(r"\s+", "-", text)


@functools.cache
def anchors(relative: str) -> frozenset[str]:
    return headings((ROOT / relative).read_text(encoding="utf-8").splitlines())


def headings(lines: list[str]) -> frozenset[str]:
    """The anchors of the headings of a Markdown text (outside fenced code)."""
    fenced, found = False, set()
    for line in lines:
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6}\s", line):
            found.add(slug(line.lstrip("#")))
    return frozenset(found)


def resolve(source: Path, target: str) -> str:
    """The repository-relative path of a link ``target`` written in ``source``."""
    joined = (source.parent / target).resolve()
    try:
        return str(joined.relative_to(ROOT)) + ("/" if target.endswith("/") else "")
    except ValueError:
        return "<outside the repository>/" + target


def looks_like_repo_path(token: str) -> bool:
    """A backticked token that names a repository path: it starts with a top-level folder of the
    repository or names a top-level file, and holds no placeholder (``<fig>``, ``*``, ``$VAR``)."""
    if any(c in token for c in "<>*{}$|=:,()[]") or token.startswith(("-", ".", "/")):
        return False
    first = token.split("/", 1)[0]
    return ("/" in token and first in repo_dirs()) or token in repo_files()


def markdown_problems(path: Path, lines: list[str] | None = None) -> list[str]:
    """The broken links and paths of a Markdown page (``lines``: its text, else read from ``path``)."""
    rel = str(path.relative_to(ROOT))
    if lines is None:
        lines = path.read_text(encoding="utf-8").splitlines()
    problems = []
    fenced = False
    for number, line in enumerate(lines, 1):
        if line.startswith("```"):
            fenced = not fenced
            continue
        where = f"{rel}:{number}"
        if not fenced:
            for target in MARKDOWN_LINK.findall(line):
                if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                    anchor = target[1:] if target.startswith("#") else None
                    if anchor is not None and anchor not in headings(lines):
                        problems.append(f"{where}: link to a missing heading {target!r}")
                    continue
                file_part, _, anchor = target.partition("#")
                resolved = resolve(path, file_part)
                if not exists(resolved):
                    problems.append(f"{where}: link to a missing file {target!r}")
                elif anchor and resolved.endswith(".md") and anchor not in anchors(resolved):
                    problems.append(f"{where}: link to a missing heading {target!r} (no '#{anchor}' in {resolved})")
        for token in BACKTICKED.findall(line):
            token = token.rstrip(".,;")
            if looks_like_repo_path(token) and not exists(token):
                problems.append(f"{where}: path {token!r} is not in the repository")
    return problems


def design_sections() -> set[str]:
    numbers = set()
    for line in (ROOT / "docs/design.md").read_text(encoding="utf-8").splitlines():
        match = re.match(r"#{2,3}\s+(\d+(?:\.\d+)?)\.?\s", line)
        if match:
            numbers.add(match.group(1))
    return numbers


def founding_problems(name: str, lines: list[str]) -> list[str]:
    return [f"{name}:{n}: {line.strip()[:110]}" for n, line in enumerate(lines, 1) if FOUNDING_REFERENCE.search(line)]


def reference_problems(path: Path, lines: list[str]) -> list[str]:
    rel = str(path.relative_to(ROOT))
    problems = []
    sections = design_sections()
    for number, line in enumerate(lines, 1):
        where = f"{rel}:{number}"
        for token in DOCS_PATH.findall(line):
            token = token.rstrip(".")
            if not exists(token):
                problems.append(f"{where}: {token!r} is not in the repository")
        for name in MD_NAME.findall(line):
            if name.startswith("docs/") or name == f"{FOUNDING}.md":
                continue  # checked above; the founding file by test_no_file_refers_to_the_founding_design_file
            candidates = {name, resolve(path, name)}
            if not (any(exists(c) for c in candidates) or any(f.endswith("/" + name) for f in repo_files())):
                problems.append(f"{where}: {name!r} is not in the repository")
        for group in DESIGN_SECTIONS.findall(line):
            for section in re.findall(r"§(\d+(?:\.\d+)?)", group):
                if section not in sections:
                    problems.append(f"{where}: docs/design.md has no section {section}")
    return problems


def test_markdown_links_and_paths_exist():
    pages = files(MARKDOWN_PAGES)
    assert any(p.name == "design.md" for p in pages) and any(p.name == "README.md" for p in pages)
    problems = [problem for page in pages for problem in markdown_problems(page)]
    assert not problems, "broken links or paths in the docs:\n" + "\n".join(problems)


def test_references_in_code_configs_and_docs_exist():
    sources = [p for p in files(CODE_FILES + MARKDOWN_PAGES) if p != Path(__file__).resolve()]
    assert len(sources) > 50
    problems = [problem for source in sources for problem in reference_problems(source, text_lines(source))]
    assert not problems, "references to files or sections that do not exist:\n" + "\n".join(problems)


def test_no_file_refers_to_the_founding_design_file():
    this = str(Path(__file__).resolve().relative_to(ROOT))
    problems = []
    for name in sorted(repo_files()):
        path = ROOT / name
        if name == this or name.startswith("results/") or path.suffix not in TEXT_SUFFIXES or not path.is_file():
            continue
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            continue
        problems += founding_problems(name, lines)
    header = f"{FOUNDING}.md is not in the repository; cite docs/design.md §N instead:\n"
    assert not problems, header + "\n".join(problems)


def test_checker_catches_broken_references():
    """The checks above fail on what they guard against (a guard that cannot fail checks nothing)."""
    page = ROOT / "docs" / "probe.md"  # never written: its lines are checked as if it were there
    broken = markdown_problems(
        page,
        [
            "## A heading",
            "see [x](missing.md), ![y](img/nope.png), [z](design.md#99-no-such-section), [w](#no-heading)",
            "and `results/fig9/no_such_table.csv`; [ok](design.md#8-compiled-kernels), [a](#a-heading)",
            "![fine](img/fig9.png), `conf/config.yaml`, `results/<fig>/done.json`, [out](https://example.org)",
        ],
    )
    assert [problem.split(": ", 1)[1] for problem in broken] == [
        "link to a missing file 'missing.md'",
        "link to a missing file 'img/nope.png'",
        "link to a missing heading 'design.md#99-no-such-section' (no '#99-no-such-section' in docs/design.md)",
        "link to a missing heading '#no-heading'",
        "path 'results/fig9/no_such_table.csv' is not in the repository",
    ], broken

    def problems_of(line: str) -> list[str]:
        return reference_problems(ROOT / "lazyq_torch" / "probe.py", [line])

    for line in (f"see {FOUNDING}.md", f"({FOUNDING} §8)", f"{FOUNDING} section 2", f"{FOUNDING}.md section 4"):
        assert founding_problems("probe.py", [line]), line
    assert not founding_problems("probe.py", ["docs/design.md §4: the DESIGNER's choice"])
    assert problems_of("docs/nothing_here.md") and problems_of("the rules of STYLE.md")
    assert problems_of("docs/design.md §11") and problems_of("docs/design.md §4, §12")
    assert not problems_of("docs/design.md §3.2, §8; benchmarks/README.md, docs/img/fig9.png and docs/api/.")


def test_mkdocs_builds_strictly(tmp_path):
    """``mkdocs build --strict``: a broken cross-reference, a missing page or a docstring that
    does not parse fails the build."""
    for module in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module.split(".")[0]) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[dev]')")
    site = tmp_path / "site"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(site),
        ],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, f"mkdocs build --strict failed:\n{result.stdout}\n{result.stderr}"
    memory_page = (site / "api" / "memory" / "index.html").read_text(encoding="utf-8")
    assert "LazyMemory" in memory_page
    assert (site / "design" / "index.html").is_file()
