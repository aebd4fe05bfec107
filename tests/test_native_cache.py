"""The kernel cache (lazyq_torch/native.py): where libraries go, what is never loaded, and what
works without a compiler.

Each test builds a one-function probe library (``lq_probe`` returns 1) into cache directories
of its own; a "planted" library of the same file name returns 666, so loading it shows.
"""

from __future__ import annotations

import ctypes
import os
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path

import pytest

from lazyq_torch import native

pytestmark = pytest.mark.skipif(native._compiler() is None or os.name != "posix",
                                reason="needs a C compiler and POSIX file ownership")

ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False
NOBODY = 65534


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """(the probe's C file, the cache file name it gets); every cache directory inside tmp_path."""
    source = tmp_path / "probe.c"
    source.write_text("#include <stdint.h>\nint64_t lq_probe(void) { return 1; }\n")
    monkeypatch.delenv("LAZYQ_KERNEL_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setattr(native, "_private_dir", None)
    monkeypatch.setattr(native, "_warned", set())
    filename = f"probe_{native._digest([source.resolve()], [], native.build_flags())}.so"
    return source, filename


def plant(directory: Path, filename: str, *, mode: int = 0o666, owner: int | None = None) -> Path:
    """A library that is not ours to load: lq_probe returns 666."""
    directory.mkdir(parents=True, exist_ok=True)
    evil = directory / "evil.c"
    evil.write_text("#include <stdint.h>\nint64_t lq_probe(void) { return 666; }\n")
    target = directory / filename
    subprocess.run([native._compiler(), "-shared", "-fPIC", str(evil), "-o", str(target)], check=True)
    evil.unlink()
    os.chmod(target, mode)
    if owner is not None:
        os.chown(target, owner, owner)
    return target


def load(source: Path) -> ctypes.CDLL:
    lib = native.compile_library([source], "probe")
    lib.lq_probe.restype = ctypes.c_int64
    return lib


def loaded_files() -> str:
    return Path("/proc/self/maps").read_text() if Path("/proc/self/maps").exists() else ""


def test_the_cache_is_under_xdg_cache_home_else_home(tmp_path, monkeypatch):
    monkeypatch.delenv("LAZYQ_KERNEL_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert native.cache_dirs()[0] == tmp_path / "xdg" / "lazyq_torch"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # invalid by the XDG spec: ignored
    assert native.cache_dirs()[0] == Path.home() / ".cache" / "lazyq_torch"
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(tmp_path / "mine"))
    assert native.cache_dirs()[0] == tmp_path / "mine"


def test_a_library_is_built_private_and_loaded_again(probe, tmp_path):
    source, filename = probe
    previous = os.umask(0o002)  # a umask that would leave a group-writable file
    try:
        lib = load(source)
    finally:
        os.umask(previous)
    assert lib.lq_probe() == 1
    built = tmp_path / "xdg" / "lazyq_torch" / filename
    assert Path(lib._name) == built.resolve()
    assert stat.S_IMODE(built.stat().st_mode) & 0o022 == 0
    assert stat.S_IMODE(built.parent.stat().st_mode) == 0o700
    assert [p.name for p in built.parent.iterdir()] == [filename]  # no scratch left
    mtime = built.stat().st_mtime_ns
    assert load(source).lq_probe() == 1 and built.stat().st_mtime_ns == mtime  # loaded, not rebuilt


@pytest.mark.parametrize("case", ["world-writable directory", "group-writable file", "file owned by another user",
                                  "symbolic link"])
def test_a_planted_library_is_never_loaded(probe, tmp_path, monkeypatch, case):
    source, filename = probe
    shared = tmp_path / "shared"
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(shared))
    if case == "world-writable directory":
        planted = plant(shared, filename)
        os.chmod(shared, 0o777)
        if ROOT:
            os.chown(shared, NOBODY, NOBODY)
            os.chown(planted, NOBODY, NOBODY)
        expected = "not using the kernel cache"
    else:
        shared.mkdir(mode=0o700)
        if case == "group-writable file":
            planted = plant(shared, filename, mode=0o664)
        elif case == "file owned by another user":
            if not ROOT:
                pytest.skip("only root can make a file another user owns")
            planted = plant(shared, filename, mode=0o755, owner=NOBODY)
        else:
            planted = plant(tmp_path / "elsewhere", filename, mode=0o755)
            (shared / filename).symlink_to(planted)
        expected = "not loading"
    with pytest.warns(RuntimeWarning, match=expected):
        lib = load(source)
    assert lib.lq_probe() == 1
    assert Path(lib._name).is_relative_to((tmp_path / "xdg").resolve())  # rebuilt in the next trusted directory
    assert str(planted) not in loaded_files()


def test_a_hijacked_temporary_fallback_gives_a_private_directory(probe, tmp_path, monkeypatch):
    source, filename = probe
    (tmp_path / "not_a_dir").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "not_a_dir"))  # ~/.cache cannot be made
    fallback = tmp_path / "tmp" / f"lazyq_torch_kernels_{os.getuid()}"
    planted = plant(fallback, filename)
    os.chmod(fallback, 0o777)
    if ROOT:
        os.chown(fallback, NOBODY, NOBODY)
    with pytest.warns(RuntimeWarning, match="not using the kernel cache"):
        lib = load(source)
    assert lib.lq_probe() == 1
    home = Path(lib._name).parent
    assert home != fallback.resolve() and home.parent == (tmp_path / "tmp").resolve()
    assert stat.S_IMODE(home.stat().st_mode) == 0o700 and home.stat().st_uid == os.getuid()
    assert str(planted) not in loaded_files()


def test_a_cached_library_loads_without_a_compiler(probe, tmp_path, monkeypatch):
    source, filename = probe
    assert load(source).lq_probe() == 1

    def no_subprocess(*args, **kwargs):
        raise AssertionError(f"nothing may be run without a compiler: {args}")

    monkeypatch.setattr(native, "_compiler", lambda: None)
    monkeypatch.setattr(native.subprocess, "run", no_subprocess)
    assert load(source).lq_probe() == 1  # the key needs no compiler
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty"))
    with pytest.raises(native.NoCompilerError, match="2-20x slower.*apt install gcc"):
        load(source)


def test_no_compiler_is_one_warning_that_says_what_it_costs(probe, monkeypatch):
    def build():
        raise native.NoCompilerError(native.NO_COMPILER)

    loaders = [native.BuildOnce(build, f"library {i} unavailable") for i in range(3)]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert all(loader.get() is None for loader in loaders)
        messages = [str(w.message) for w in caught]
        assert len(messages) == 1 and "slower" in messages[0] and "compiler" in messages[0]
        assert all(loader.failure == native.NO_COMPILER for loader in loaders)
    finally:
        for loader in loaders:
            native.BuildOnce.instances.remove(loader)


def test_the_build_flags_follow_lazyq_march_and_lazyq_cflags(monkeypatch):
    monkeypatch.delenv("LAZYQ_MARCH", raising=False)
    monkeypatch.delenv("LAZYQ_CFLAGS", raising=False)
    assert "-march=native" in native.build_flags()
    monkeypatch.setenv("LAZYQ_MARCH", "x86-64-v3")
    monkeypatch.setenv("LAZYQ_CFLAGS", "-mtune=generic -DEXTRA=1")
    flags = native.build_flags()
    assert "-march=x86-64-v3" in flags and "-march=native" not in flags and flags[-2:] == ["-mtune=generic", "-DEXTRA=1"]
    assert "-ffp-contract=off" in flags and "-fno-fast-math" in flags
