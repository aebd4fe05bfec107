"""The kernel cache (lazyq_torch/native/cache.py, build.py): where libraries go, what is never loaded, and what
works without a compiler.

Each test builds a one-function probe library (``lq_probe`` returns 1) into cache directories
of its own; a "planted" library of the same file name returns 666, so loading it shows.
"""

from __future__ import annotations

import ctypes
import os
import signal
import stat
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import pytest

from lazyq_torch import native

pytestmark = pytest.mark.skipif(
    native._compiler() is None or os.name != "posix", reason="needs a C compiler and POSIX file ownership"
)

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
    monkeypatch.setattr(native.cache, "_private_dir", None)
    monkeypatch.setattr(native.build, "_warned", set())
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


LOADINGS = {
    "through /proc/self/fd": {},
    "by path, ancestors checked": {"_FD_PATHS": False},
    "by path, no descriptors": {"_FD_PATHS": False, "_BY_FD": False},
}


@pytest.fixture(params=list(LOADINGS))
def loading(request, monkeypatch):
    """Each way the cache can be checked and loaded: Linux's, other POSIX systems', and by path
    alone (no ``O_NOFOLLOW`` or ``dir_fd``)."""
    if request.param == "through /proc/self/fd" and not native.cache._FD_PATHS:
        pytest.skip("no /proc/self/fd here")
    for name, value in LOADINGS[request.param].items():
        monkeypatch.setattr(native.cache, name, value)
    return request.param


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


def test_a_library_is_built_private_and_loaded_again(probe, tmp_path, loading):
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


@pytest.mark.parametrize(
    "case", ["world-writable directory", "group-writable file", "file owned by another user", "symbolic link"]
)
def test_a_planted_library_is_never_loaded(probe, tmp_path, monkeypatch, case, loading):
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


def test_a_hijacked_temporary_fallback_gives_a_private_directory(probe, tmp_path, monkeypatch, loading):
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

    monkeypatch.setattr(native.build, "_compiler", lambda: None)
    monkeypatch.setattr(subprocess, "run", no_subprocess)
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
    assert (
        "-march=x86-64-v3" in flags and "-march=native" not in flags and flags[-2:] == ["-mtune=generic", "-DEXTRA=1"]
    )
    assert "-ffp-contract=off" in flags and "-fno-fast-math" in flags


# ------------------------------------------------------------------ races, links, killed builds
SWAPPER = r"""
#define _GNU_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <fcntl.h>
#include <unistd.h>
#ifdef __linux__
#include <sys/syscall.h>
#endif
/* Swaps two directories for ever, as another user allowed to write their parent could. */
int main(int argc, char **argv) {
    for (;;) {
#if defined(__linux__) && defined(SYS_renameat2)
        if (syscall(SYS_renameat2, AT_FDCWD, argv[1], AT_FDCWD, argv[2], 2 /* RENAME_EXCHANGE */) == 0) continue;
#endif
        rename(argv[1], argv[3]); rename(argv[2], argv[1]); rename(argv[3], argv[2]);
    }
}
"""

PLANTED = r"""
#include <stdio.h>
#include <stdint.h>
__attribute__((constructor)) static void planted(void) {
    FILE *marker = fopen(MARKER, "a");
    if (marker) { fputs("the planted library ran\n", marker); fclose(marker); }
}
int64_t lq_probe(void) { return 666; }
"""

RACE_TRIES = int(os.environ.get("LAZYQ_RACE_TRIES", "2000"))


def compile_c(text: str, target: Path, *flags: str, shared: bool = True) -> Path:
    source = target.with_suffix(".c")
    source.write_text(text)
    subprocess.run(
        [native._compiler(), *(["-shared", "-fPIC"] if shared else []), *flags, str(source), "-o", str(target)],
        check=True,
    )
    source.unlink()
    return target


def swap_race(tmp_path: Path, source: Path, monkeypatch, tries: int) -> dict[str, int]:
    """Loads of the probe while another process swaps its cache directory with a planted one.

    ``shared`` is writable by everybody (not sticky), as a shared project folder can be; in it
    ``cache`` is ours (mode 0700) and ``planted`` is not ours to trust (another user's where the
    test runs as root, else world-writable). Each try loads a library of its own name (both
    directories hold one of each name: hard links of one good and one planted file), so that no
    load is answered by one already loaded under the same path."""
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    cache, planted = shared / "cache", shared / "planted"
    cache.mkdir(mode=0o700)
    planted.mkdir(mode=0o755)
    marker = tmp_path / "planted_ran"
    good = compile_c(source.read_text(), tmp_path / "good.so")
    evil = compile_c(PLANTED, tmp_path / "evil.so", f'-DMARKER="{marker}"')
    for i in range(tries):
        os.link(good, cache / f"probe_{i:016x}.so")
        os.link(evil, planted / f"probe_{i:016x}.so")
    if ROOT:
        for path in [planted, *planted.iterdir()]:
            os.chown(path, NOBODY, NOBODY)
    else:
        os.chmod(planted, 0o777)
    swapper = compile_c(SWAPPER, tmp_path / "swapper", shared=False)
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(cache))
    monkeypatch.setattr(native.build, "_compiler", lambda: None)  # a try that finds no trusted library fails fast
    counts = {"good": 0, "planted": 0, "refused": 0}
    process = subprocess.Popen([str(swapper), str(cache), str(planted), str(shared / "aside")])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for i in range(tries):
                monkeypatch.setattr(native.build, "_digest", lambda *args, i=i: f"{i:016x}")
                try:
                    value = load(source).lq_probe()
                except native.NoCompilerError:
                    counts["refused"] += 1
                    continue
                counts["good" if value == 1 else "planted"] += 1
    finally:
        process.kill()
        process.wait()
    counts["constructor_ran"] = marker.exists()
    return counts


def test_a_cache_directory_swapped_while_it_loads_never_loads_the_planted_library(probe, tmp_path, monkeypatch):
    source, _ = probe
    counts = swap_race(tmp_path, source, monkeypatch, RACE_TRIES)
    assert counts["planted"] == 0 and not counts["constructor_ran"], counts
    assert counts["good"] > 0 and counts["refused"] > 0, counts  # the swaps happened during the loads


@pytest.mark.slow
def test_a_cache_directory_swapped_while_it_loads_never_loads_the_planted_library_long(probe, tmp_path, monkeypatch):
    source, _ = probe
    counts = swap_race(tmp_path, source, monkeypatch, 20_000)
    assert counts["planted"] == 0 and not counts["constructor_ran"], counts
    assert counts["good"] > 0 and counts["refused"] > 0, counts


def test_the_temporary_fallback_is_never_reached_through_a_link(probe, tmp_path, monkeypatch, loading):
    """Another user's link ``<tmp>/lazyq_torch_kernels_<uid>`` to a directory of ours must not
    redirect the builds into it."""
    source, _ = probe
    (tmp_path / "not_a_dir").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "not_a_dir"))  # ~/.cache cannot be made
    victim = tmp_path / "victims_own_directory"
    victim.mkdir(mode=0o700)
    fallback = tmp_path / "tmp" / f"lazyq_torch_kernels_{os.getuid()}"
    fallback.symlink_to(victim)
    with pytest.warns(RuntimeWarning, match="not using the kernel cache .*: a symbolic link"):
        lib = load(source)
    assert lib.lq_probe() == 1
    assert list(victim.iterdir()) == []
    home = Path(lib._name).parent
    assert home != victim and home.parent == (tmp_path / "tmp").resolve() and not home.is_symlink()
    assert stat.S_IMODE(home.stat().st_mode) == 0o700 and home.stat().st_uid == os.getuid()


def test_the_user_s_own_cache_may_be_named_through_a_link(probe, tmp_path, monkeypatch):
    source, filename = probe
    real = tmp_path / "real_cache"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(tmp_path / "link"))
    assert load(source).lq_probe() == 1
    assert (real / filename).is_file()


def test_what_a_build_killed_during_its_compile_leaves_is_removed_by_the_next(probe, tmp_path, monkeypatch):
    source, filename = probe
    cache = tmp_path / "cache"
    slow_cc = tmp_path / "slow_cc"
    slow_cc.write_text("#!/bin/sh\nexec sleep 60\n")
    slow_cc.chmod(0o755)
    env = {
        **os.environ,
        "LAZYQ_KERNEL_CACHE": str(cache),
        "CC": str(slow_cc),
        "XDG_CACHE_HOME": str(tmp_path / "x"),
        "PYTHONPATH": os.pathsep.join([str(Path(native.__file__).parents[2]), os.environ.get("PYTHONPATH", "")]),
    }
    build = "import sys; from lazyq_torch import native; native.compile_library([sys.argv[1]], 'probe')"
    builder = subprocess.Popen([sys.executable, "-c", build, str(source)], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not [p for p in cache.glob("*") if p.is_dir()] and time.monotonic() < deadline:
            assert builder.poll() is None, "the build ended before it could be killed"
            time.sleep(0.05)
    finally:
        os.killpg(builder.pid, signal.SIGKILL)
        builder.wait()
    left = [p.name for p in cache.iterdir()]
    assert left, "the killed build left nothing to remove"
    legacy = cache / "tmpab_cd123"  # what older versions left
    legacy.mkdir()
    os.utime(legacy, (time.time() - 3600, time.time() - 3600))
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(cache))
    assert load(source).lq_probe() == 1
    assert [p.name for p in cache.iterdir()] == [filename]


def test_a_live_build_s_directory_is_kept_and_an_old_one_removed(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    mark, host = native._BUILD_MARK, native._host_tag()
    dead = subprocess.Popen(["true"])
    dead.wait()
    hour_ago = time.time() - 3600
    names = {
        "live": f"{mark}{os.getpid()}-{host}-0000",
        "dead": f"{mark}{dead.pid}-{host}-0000",
        "old": f"{mark}{os.getpid()}-{host}-1111",
        "other host": f"{mark}{dead.pid}-0123abcd-0000",
        "old other host": f"{mark}{dead.pid}-0123abcd-1111",
        "legacy": "tmpab_cd123",
        "old legacy": "tmpab_cd456",
        "not ours": "tmp_results",
    }
    for key, name in names.items():
        (cache / name).mkdir()
        (cache / name / "half_built.so").write_text("")
        if key.startswith("old"):
            os.utime(cache / name, (hour_ago, hour_ago))
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "kept").write_text("")
    link = cache / f"{mark}{dead.pid}-{host}-link"  # not a directory of a build: never followed
    link.symlink_to(outside)
    os.utime(link, (hour_ago, hour_ago), follow_symlinks=False)
    with native._CacheDir.open(cache, create=False, follow=False) as opened:
        removed = opened.remove_stale_builds()
    assert sorted(removed) == sorted(names[key] for key in ("dead", "old", "old other host", "old legacy"))
    assert sorted(p.name for p in cache.iterdir()) == sorted(
        [*(names[k] for k in ("live", "other host", "legacy", "not ours")), link.name]
    )
    assert (outside / "kept").exists()


def test_without_proc_a_cache_whose_ancestor_others_may_write_is_refused(probe, tmp_path, monkeypatch):
    """Where no descriptor pins the library (no /proc/self/fd), another user able to write an
    ancestor (not sticky) could swap the cache between the check and the load: refused."""
    source, _ = probe
    monkeypatch.setattr(native.cache, "_FD_PATHS", False)
    shared = tmp_path / "shared"
    (shared / "cache").mkdir(parents=True, mode=0o700)
    os.chmod(shared, 0o777)
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(shared / "cache"))
    with pytest.warns(RuntimeWarning, match=f"its ancestor {shared} is writable by group or others and not sticky"):
        lib = load(source)
    assert lib.lq_probe() == 1 and Path(lib._name).is_relative_to((tmp_path / "xdg").resolve())
    os.chmod(shared, 0o1777)  # sticky, as /tmp: nobody else may rename what is ours in it
    native._CacheDir.open(shared / "cache", create=False, follow=True).close()
