"""Memory files verified, not trusted: checksums, bounded reads, non-regular files, deterministic
bytes, no temporary file left behind by a killed save, version-1 files, empty memories, deeply nested
metadata, and a random-mutation fuzz (docs/design.md §3.2)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import random
import re
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import safetensors.torch
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lazyq_torch.memory import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_METADATA_DEPTH,
    LazyMemory,
    MemoryFileError,
    remove_stale_temporaries,
)

ROOT = Path(__file__).resolve().parents[1]

TENSOR_NAMES = ("situations", "actions", "next_situations", "utilities", "counts")


def make_memory(n: int = 6, d: int = 4, seed: int = 0) -> LazyMemory:
    generator = torch.Generator().manual_seed(seed)
    actions = torch.stack([2 * torch.rand(n, generator=generator) - 1, torch.rand(n, generator=generator)], dim=1)
    return LazyMemory(
        situations=torch.rand(n, d, generator=generator),
        actions=actions,
        next_situations=torch.rand(n, d, generator=generator),
        utilities=torch.randint(-1, 2, (n,), generator=generator),
        counts=torch.randint(0, 20, (n,), generator=generator),
        metadata={"n_sectors": d // 2, "sensor_range": [1.0, 0.5], "exploration": {"n_steps": n, "seed": seed}},
    )


def identical(a: LazyMemory, b: LazyMemory) -> bool:
    """Bit-identical tensors (so -0.0 differs from 0.0) and equal metadata."""
    if a.metadata != b.metadata:
        return False
    for name in TENSOR_NAMES:
        x, y = getattr(a, name), getattr(b, name)
        if x.dtype != y.dtype or x.shape != y.shape:
            return False
        if x.dtype == torch.float32:
            x, y = x.view(torch.int32), y.view(torch.int32)
        if not torch.equal(x, y):
            return False
    return True


def _fuzz_module():
    """``benchmarks/bench_memory_fuzz.py``: the fuzz itself and the raw file helpers (``split`` a file
    into its header and body, ``join`` them back), written there without lazyq_torch."""
    spec = importlib.util.spec_from_file_location("bench_memory_fuzz", ROOT / "benchmarks" / "bench_memory_fuzz.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_FUZZ = _fuzz_module()
split, join = _FUZZ.split, _FUZZ.join


def refuse(path, reason: str):
    return pytest.raises(MemoryFileError, match=re.escape(str(path)) + ".*" + reason)


# ------------------------------------------------------------------------------ checksums and layout
def test_the_issue_examples_are_refused(tmp_path):
    """One byte XOR 0x40 in situations, and situations / next_situations with swapped offsets."""
    path = tmp_path / "m.safetensors"
    memory = make_memory(n=100, d=32)
    memory.situations[0, 0] = 0.0  # so that XOR 0x40 on its high byte would read 2.0
    memory.save(path)
    data = path.read_bytes()
    header, body = split(data)
    start = header["situations"]["data_offsets"][0]
    flipped = bytearray(data)
    flipped[len(data) - len(body) + start + 3] ^= 0x40
    path.write_bytes(bytes(flipped))
    with refuse(path, "checksum mismatch for tensor situations"):
        LazyMemory.load(path)

    swapped = dict(header)
    swapped["situations"] = {**header["situations"], "data_offsets": header["next_situations"]["data_offsets"]}
    swapped["next_situations"] = {**header["next_situations"], "data_offsets": header["situations"]["data_offsets"]}
    path.write_bytes(join(swapped, body))
    with refuse(path, "corrupt data offsets|checksum mismatch"):
        LazyMemory.load(path)


def test_swapped_offsets_with_the_writers_order_restored_still_fail_the_checksums(tmp_path):
    """Swap the two tensors' bytes and their offsets consistently: the checksums name the tensor."""
    path = tmp_path / "m.safetensors"
    make_memory(n=10, d=4).save(path)
    header, body = split(path.read_bytes())
    (a0, a1), (b0, b1) = header["next_situations"]["data_offsets"], header["situations"]["data_offsets"]
    assert a1 == b0  # adjacent, same size: the file order is kept when their bytes change places
    body = body[:a0] + body[b0:b1] + body[a0:a1] + body[b1:]
    path.write_bytes(join(header, body))
    with refuse(path, "checksum mismatch for tensor next_situations"):
        LazyMemory.load(path)


def test_metadata_edit_is_refused(tmp_path):
    path = tmp_path / "m.safetensors"
    make_memory().save(path)
    header, body = split(path.read_bytes())
    metadata = json.loads(header["__metadata__"]["metadata"])
    metadata["n_sectors"] = 3
    header["__metadata__"]["metadata"] = json.dumps(metadata, sort_keys=True)
    path.write_bytes(join(header, body))
    with refuse(path, "checksum mismatch for the metadata"):
        LazyMemory.load(path)


@pytest.mark.parametrize("key", ["sha256_situations", "sha256_metadata", "sha256_counts"])
def test_a_missing_checksum_is_refused(tmp_path, key):
    path = tmp_path / "m.safetensors"
    make_memory().save(path)
    header, body = split(path.read_bytes())
    del header["__metadata__"][key]
    path.write_bytes(join(header, body))
    with refuse(path, f"no checksum entries \\['{key}'\\]"):
        LazyMemory.load(path)


def test_tensors_out_of_the_writers_order_are_refused(tmp_path):
    """Contiguous but reordered (utilities moved to the front): not a file that save wrote."""
    path = tmp_path / "m.safetensors"
    make_memory().save(path)
    header, body = split(path.read_bytes())
    u0, u1 = header["utilities"]["data_offsets"]
    size = u1 - u0
    body = body[u0:u1] + body[:u0]
    for name in TENSOR_NAMES:
        if name == "utilities":
            header[name]["data_offsets"] = [0, size]
        else:
            start, end = header[name]["data_offsets"]
            header[name]["data_offsets"] = [start + size, end + size]
    path.write_bytes(join(header, body))
    with refuse(path, "corrupt data offsets \\(tensors stored in the order"):
        LazyMemory.load(path)


def test_a_huge_declared_shape_is_refused_before_any_allocation(tmp_path):
    path = tmp_path / "m.safetensors"
    make_memory().save(path)
    header, body = split(path.read_bytes())
    n = 10**12
    offset = 0
    for name in ("actions", "next_situations", "situations", "counts", "utilities"):
        shape = [n, 2] if name == "actions" else [n, 4] if "situations" in name else [n]
        size = {"actions": 8, "counts": 2, "utilities": 1}.get(name, 16) * n
        header[name]["shape"], header[name]["data_offsets"] = shape, [offset, offset + size]
        offset += size
    path.write_bytes(join(header, body))
    with refuse(path, "truncated file \\(tensor actions ends at byte"):
        LazyMemory.load(path)


# ------------------------------------------------------------------------------ fuzz
def _mutations(valid: bytes, rng: random.Random):
    """(kind, payload) for a few hundred mutations of a valid file."""
    header, body = split(valid)
    header_end = len(valid) - len(body)
    names = list(TENSOR_NAMES)
    for trial in range(420):
        kind = ("flip", "xor", "truncate", "insert", "delete", "swap_offsets", "swap_shapes", "header_len")[trial % 8]
        payload = bytearray(valid)
        if kind == "flip":
            for _ in range(rng.randrange(1, 4)):
                payload[rng.randrange(len(payload))] ^= 1 << rng.randrange(8)
        elif kind == "xor":
            position = rng.randrange(header_end, len(payload)) if trial % 16 < 8 else rng.randrange(len(payload))
            payload[position] ^= rng.randrange(1, 256)
        elif kind == "truncate":
            del payload[rng.randrange(len(payload)) :]
        elif kind == "insert":
            position = rng.randrange(len(payload) + 1)
            payload[position:position] = rng.randbytes(rng.choice([1, 2, 4, 8, rng.randrange(1, 64)]))
        elif kind == "delete":
            position = rng.randrange(len(payload))
            del payload[position : position + rng.choice([1, 4, 8, rng.randrange(1, 64)])]
        elif kind in ("swap_offsets", "swap_shapes"):
            a, b = rng.sample(names, 2)
            edited = json.loads(json.dumps(header))
            field = "data_offsets" if kind == "swap_offsets" else "shape"
            edited[a][field], edited[b][field] = edited[b][field], edited[a][field]
            payload = bytearray(join(edited, body))
        else:  # a random header length
            payload[:8] = struct.pack(
                "<Q", rng.choice([0, 1, 7, header_end - 9, header_end - 7, 2**63, rng.randrange(2**64)])
            )
        yield kind, bytes(payload)


def test_fuzz_every_mutation_is_refused_or_loads_the_original(tmp_path):
    """A few hundred mutations, each loaded in-process: a MemoryFileError, or exactly the original
    tensors and metadata (e.g. a flipped padding space that is still JSON whitespace), never anything else."""
    original = make_memory(n=6, d=4)
    valid_path = tmp_path / "valid.safetensors"
    original.save(valid_path)
    valid = valid_path.read_bytes()
    path = tmp_path / "fuzz.safetensors"
    rng = random.Random(15)
    outcomes: dict[str, dict[str, int]] = {}
    for kind, payload in _mutations(valid, rng):
        path.write_bytes(payload)
        counts = outcomes.setdefault(kind, {"refused": 0, "original": 0})
        try:
            loaded = LazyMemory.load(path)
        except MemoryFileError as err:
            assert str(path) in str(err)
            counts["refused"] += 1
            continue
        assert payload == valid or identical(loaded, original), (kind, payload)
        counts["original"] += 1
    assert sum(c["refused"] + c["original"] for c in outcomes.values()) == 420
    assert all(c["refused"] > 0 for c in outcomes.values()), outcomes


# ------------------------------------------------------------------------------ what is not a memory file
def _load_in_subprocess(path: str) -> subprocess.CompletedProcess:
    """Load in a fresh process (a hang fails the test by its timeout); prints the error and the
    process's own peak RSS: Linux's VmHWM (``ru_maxrss`` of a child started by fork and exec can
    report the parent's RSS at the fork, the test process's, not the load's), else ``ru_maxrss``."""
    code = textwrap.dedent(f"""
        import re, resource, sys
        from lazyq_torch.memory import LazyMemory, MemoryFileError
        try:
            LazyMemory.load({path!r})
        except MemoryFileError as err:
            print("refused:", err)
        try:
            with open("/proc/self/status") as status:
                peak = int(re.search(r"VmHWM:\\s+(\\d+) kB", status.read()).group(1)) // 1024
        except OSError:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
        print("peak_rss_mb:", peak)
    """)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def _peak_rss_mb(output: str) -> int:
    return int(re.search(r"peak_rss_mb: (\d+)", output).group(1))


def test_dev_zero_is_refused_without_reading_it():
    result = _load_in_subprocess("/dev/zero")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "refused: cannot load lazy memory '/dev/zero': cannot read a character device" in result.stdout
    assert _peak_rss_mb(result.stdout) < 1024  # the issue's old behaviour: 3.2 GB, then MemoryError


def test_a_fifo_with_no_writer_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.safetensors"
    os.mkfifo(fifo)
    result = _load_in_subprocess(str(fifo))  # the old loader blocked forever in open()
    assert result.returncode == 0, result.stderr[-2000:]
    assert "cannot read a FIFO (named pipe) as a memory file" in result.stdout


def test_a_directory_is_refused(tmp_path):
    with refuse(tmp_path, "cannot read a directory as a memory file"):
        LazyMemory.load(tmp_path)


def test_a_symlink_to_a_device_is_refused(tmp_path):
    link = tmp_path / "m.safetensors"
    link.symlink_to("/dev/zero")
    with refuse(link, "cannot read a character device"):
        LazyMemory.load(link)


def test_a_sparse_gigabyte_of_zeros_is_refused_from_its_first_bytes(tmp_path):
    path = tmp_path / "zeros.safetensors"
    with open(path, "wb") as sink:
        sink.truncate(1 << 30)
    with refuse(path, r"corrupt header \(header length 0\)"):
        LazyMemory.load(path)
    result = _load_in_subprocess(str(path))
    assert "refused:" in result.stdout and _peak_rss_mb(result.stdout) < 1024, result.stdout + result.stderr


def test_a_valid_header_before_a_sparse_gigabyte_is_refused_without_reading_the_data(tmp_path):
    """The declared sizes are checked against the file's size before any tensor is read."""
    path = tmp_path / "padded.safetensors"
    make_memory().save(path)
    with open(path, "r+b") as sink:
        sink.truncate(1 << 30)
    result = _load_in_subprocess(str(path))
    assert "unexpected bytes after the tensor data" in result.stdout, result.stdout + result.stderr
    assert _peak_rss_mb(result.stdout) < 1024


# ------------------------------------------------------------------------------ format version 1
def write_version_1(path, memory: LazyMemory) -> None:
    """A file exactly as format version 1 wrote it (safetensors' own writer, no checksums)."""
    tensors = {name: getattr(memory, name).contiguous() for name in TENSOR_NAMES}
    header = {"format": FORMAT_NAME, "format_version": "1", "metadata": json.dumps(memory.metadata, sort_keys=True)}
    safetensors.torch.save_file(tensors, str(path), metadata=header)


def test_version_1_files_are_refused_with_how_to_resave_and_upgrade(tmp_path):
    assert FORMAT_VERSION == "2"
    path = tmp_path / "old.safetensors"
    memory = make_memory(n=9)
    write_version_1(path, memory)
    with refuse(
        path,
        re.escape("has no checksums") + ".*" + re.escape("LazyMemory.load(path, allow_unverified=True).save(path)"),
    ):
        LazyMemory.load(path)
    old = LazyMemory.load(path, allow_unverified=True)
    assert identical(old, memory)
    old.save(path)
    assert identical(LazyMemory.load(path), memory)
    assert split(path.read_bytes())[0]["__metadata__"]["format_version"] == "2"


def test_version_1_files_still_get_every_structural_check(tmp_path):
    path = tmp_path / "old.safetensors"
    write_version_1(path, make_memory(n=9))
    data = path.read_bytes()
    path.write_bytes(data[:-1])
    with refuse(path, "truncated"):
        LazyMemory.load(path, allow_unverified=True)


# ------------------------------------------------------------------------------ deterministic bytes
_SAVE_SCRIPT = textwrap.dedent("""
    import sys, torch
    from lazyq_torch.memory import LazyMemory
    generator = torch.Generator().manual_seed(5)
    names = {f"key_{i}" for i in range(40)}  # a set: its order depends on PYTHONHASHSEED
    metadata = {name: {"nested_" + name: int(name[4:]), "z": [1, 2], "a": None} for name in names}
    LazyMemory(situations=torch.rand(50, 8, generator=generator), actions=torch.rand(50, 2, generator=generator),
               next_situations=torch.rand(50, 8, generator=generator),
               utilities=torch.randint(-1, 2, (50,), generator=generator), counts=torch.arange(50),
               metadata=metadata).save(sys.argv[1])
""")


def test_the_same_memory_gives_the_same_bytes_in_two_processes(tmp_path):
    paths = []
    for hash_seed in ("1", "2"):
        path = tmp_path / f"m{hash_seed}.safetensors"
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        result = subprocess.run(
            [sys.executable, "-c", _SAVE_SCRIPT, str(path)], capture_output=True, text=True, timeout=120, env=env
        )
        assert result.returncode == 0, result.stderr[-2000:]
        paths.append(path)
    first, second = (p.read_bytes() for p in paths)
    assert first == second
    # the stored metadata is in sorted key order whatever the insertion order was
    orders = [list(json.loads(split(p.read_bytes())[0]["__metadata__"]["metadata"])) for p in paths]
    assert orders[0] == sorted(orders[0])


def test_the_same_memory_saved_twice_gives_the_same_bytes(tmp_path):
    make_memory(n=30).save(tmp_path / "a.safetensors")
    LazyMemory.load(tmp_path / "a.safetensors").save(tmp_path / "b.safetensors")
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


# ------------------------------------------------------------------------------ no temporary file left behind
def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_stale_temporaries_of_dead_saves_are_removed_and_live_ones_kept(tmp_path):
    path = tmp_path / "m.safetensors"
    dead = tmp_path / f".m.safetensors.lazyq-tmp-{_dead_pid()}-0a1b2c"
    live = tmp_path / f".m.safetensors.lazyq-tmp-{os.getpid()}-3d4e5f"
    old_live = tmp_path / f".m.safetensors.lazyq-tmp-{os.getpid()}-777777"
    other_target = tmp_path / f".other.safetensors.lazyq-tmp-{_dead_pid()}-0a1b2c"
    for stale in (dead, live, old_live, other_target):
        stale.write_bytes(b"partial")
    two_days_ago = time.time() - 2 * 86400
    os.utime(old_live, (two_days_ago, two_days_ago))
    make_memory().save(path)
    assert sorted(os.listdir(tmp_path)) == sorted([path.name, live.name, other_target.name])
    assert remove_stale_temporaries(tmp_path / "other.safetensors") == [str(other_target)]


_KILLED_SAVER = textwrap.dedent("""
    import sys, torch
    from lazyq_torch.memory import LazyMemory
    def memory(seed):
        generator = torch.Generator().manual_seed(seed)
        n = 1_000_000
        return LazyMemory(situations=torch.rand(n, 16, generator=generator), actions=torch.rand(n, 2, generator=generator),
                          next_situations=torch.rand(n, 16, generator=generator),
                          utilities=torch.randint(-1, 2, (n,), generator=generator), metadata={"seed": seed})
    first, second = memory(1), memory(2)
    first.save(sys.argv[1])
    print("saved", flush=True)
    while True:
        second.save(sys.argv[1])
""")


def test_a_save_killed_midway_leaves_the_target_intact_and_the_next_save_cleans_up(tmp_path):
    """SIGKILL while the temporary file is being written (about 140 MB per save)."""
    path = tmp_path / "big.safetensors"
    saver = subprocess.Popen([sys.executable, "-c", _KILLED_SAVER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert saver.stdout.readline().strip() == "saved"
        temporaries: list[str] = []
        for _ in range(2_000_000):
            temporaries = [name for name in os.listdir(tmp_path) if ".lazyq-tmp-" in name]
            if temporaries:
                break
        saver.send_signal(signal.SIGKILL)
    finally:
        saver.kill()
        saver.wait()
    left = [name for name in os.listdir(tmp_path) if ".lazyq-tmp-" in name]
    assert temporaries and left, "the kill must land during a save"
    assert all(name.startswith(f".big.safetensors.lazyq-tmp-{saver.pid}-") for name in left)
    loaded = LazyMemory.load(path)  # intact: the first or a complete second memory, nothing else
    assert len(loaded) == 1_000_000 and loaded.metadata["seed"] in (1, 2)
    make_memory().save(path)
    assert os.listdir(tmp_path) == [path.name]


# ------------------------------------------------------------------------------ the format, written by safetensors
DATA = Path(__file__).resolve().parent / "data"


@pytest.mark.parametrize("name", ["memory_format2", "memory_format2_no_counts"])
def test_committed_format_2_files_load_and_save_to_the_same_bytes(tmp_path, name):
    """Files written by the format-2 writer before safetensors wrote them: the same format, byte for byte."""
    original = DATA / f"{name}.safetensors"
    memory = LazyMemory.load(original)
    assert len(memory) == 5 and memory.dim == 4 and (memory.counts is not None) == (name == "memory_format2")
    memory.save(tmp_path / "again.safetensors")
    assert (tmp_path / "again.safetensors").read_bytes() == original.read_bytes()


def test_many_metadata_entries_come_out_in_sorted_order(tmp_path):
    """safetensors writes ``__metadata__`` in hash order; the saved header is in sorted order, every time."""
    path = tmp_path / "m.safetensors"
    make_memory().save(path)
    header, _ = split(path.read_bytes())
    assert list(header["__metadata__"]) == sorted(header["__metadata__"])
    assert list(header)[0] == "__metadata__"


# ------------------------------------------------------------------------------ an empty memory
def empty_memory(counts: bool = True) -> LazyMemory:
    return LazyMemory(
        situations=torch.zeros(0, 4),
        actions=torch.zeros(0, 2),
        next_situations=torch.zeros(0, 4),
        utilities=torch.zeros(0),
        counts=torch.zeros(0) if counts else None,
        metadata={"n_sectors": 2},
    )


@pytest.mark.parametrize("counts", [True, False])
def test_an_empty_memory_saves_and_loads(tmp_path, counts):
    path = tmp_path / "empty.safetensors"
    empty_memory(counts).save(path)
    loaded = LazyMemory.load(path)
    assert identical(loaded, empty_memory(counts)) if counts else loaded == empty_memory(counts)
    assert len(loaded) == 0 and loaded.dim == 4 and (loaded.counts is not None) == counts


def test_a_well_formed_empty_file_written_by_safetensors_loads(tmp_path):
    """N = 0 tensors (shapes [0, 4], [0, 2], [0]) with checksums computed without lazyq_torch."""
    import hashlib

    tensors = {
        "situations": torch.zeros(0, 4),
        "actions": torch.zeros(0, 2),
        "next_situations": torch.zeros(0, 4),
        "utilities": torch.zeros(0, dtype=torch.int8),
    }
    text = json.dumps({"n_entries": 0})
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "metadata": text,
        "sha256_metadata": hashlib.sha256(f"{FORMAT_NAME}\0{FORMAT_VERSION}\0{text}".encode()).hexdigest(),
    }
    for name, tensor in tensors.items():
        dtype = "I8" if name == "utilities" else "F32"
        described = f"{name}\0{dtype}\0{json.dumps(list(tensor.shape))}\0"
        header[f"sha256_{name}"] = hashlib.sha256(described.encode()).hexdigest()
    path = tmp_path / "empty.safetensors"
    safetensors.torch.save_file(tensors, str(path), metadata=header)
    loaded = LazyMemory.load(path)
    assert len(loaded) == 0 and loaded.dim == 4 and loaded.counts is None


# ------------------------------------------------------------------------------ metadata the writer accepts
def nested(depth: int, leaf=1):
    """A dict of ``depth`` levels: depth 1 is {"a": leaf}."""
    value = leaf
    for level in range(depth):
        value = {"a": value} if level % 2 == 0 or level == depth - 1 else [value]
    return value


def test_nested_depth_is_counted_as_documented():
    from lazyq_torch.memory_file import json_depth

    assert [json_depth(x) for x in (1, {}, {"a": [1]}, nested(7), {"t": torch.zeros(2, 3)})] == [0, 1, 2, 7, 3]
    cycle: dict = {}
    cycle["self"] = cycle
    assert json_depth(cycle, limit=100) == 101


@pytest.mark.parametrize("depth", [500, 750, 990])
def test_metadata_nested_hundreds_of_levels_with_checksums_recomputed_is_a_memory_file_error(tmp_path, depth):
    path = tmp_path / "deep.safetensors"
    make_memory().save(path)
    header, body = split(path.read_bytes())
    text = '{"a": [' * (depth // 2) + "1" + "]}" * (depth // 2)  # valid JSON, written without recursion
    header["__metadata__"]["metadata"] = text
    header["__metadata__"]["sha256_metadata"] = hashlib.sha256(
        f"{FORMAT_NAME}\0{FORMAT_VERSION}\0{text}".encode()
    ).hexdigest()
    path.write_bytes(join(header, body))
    with refuse(path, f"nested more than {MAX_METADATA_DEPTH} levels deep"):
        LazyMemory.load(path)


def test_the_deepest_metadata_the_constructor_accepts_saves_and_loads(tmp_path):
    path = tmp_path / "m.safetensors"
    memory = make_memory(n=3)._replace(metadata=nested(MAX_METADATA_DEPTH))
    memory.save(path)
    assert LazyMemory.load(path).metadata == memory.metadata
    tensor_leaf = {"x": nested(MAX_METADATA_DEPTH - 2, torch.zeros(1, 1))}  # 1 + 98 + 2 levels
    for too_deep in (nested(MAX_METADATA_DEPTH + 1), nested(990), tensor_leaf):
        with pytest.raises(
            ValueError,
            match=f"^metadata must nest dicts and lists at most {MAX_METADATA_DEPTH}"
            "|^metadata must be JSON-serialisable",
        ):
            make_memory(n=3)._replace(metadata=too_deep)
    cycle: dict = {}
    cycle["self"] = cycle
    with pytest.raises(ValueError, match="^metadata must nest"):
        make_memory(n=3)._replace(metadata=cycle)


def test_metadata_too_large_for_a_header_is_refused_by_the_writer_and_nothing_is_written(tmp_path):
    path = tmp_path / "m.safetensors"
    memory = make_memory(n=3)._replace(metadata={"blob": "x" * (16 * 1024 * 1024)})
    with pytest.raises(ValueError, match="metadata is too large to save"):
        memory.save(path)
    assert os.listdir(tmp_path) == []


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3),
    max_leaves=20,
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(metadata=st.dictionaries(st.text(max_size=6), json_values, max_size=4), depth=st.integers(0, 100))
def test_any_metadata_the_constructor_accepts_loads_again(tmp_path, metadata, depth):
    try:
        memory = make_memory(n=2)._replace(metadata={**metadata, "chain": nested(depth)} if depth else metadata)
    except ValueError:
        return  # refused by the writer: nothing to load
    path = tmp_path / "m.safetensors"
    memory.save(path)
    assert LazyMemory.load(path).metadata == memory.metadata


# ------------------------------------------------------------------------------ bounded reads
def test_a_header_length_of_a_gigabyte_is_refused_without_reading_it(tmp_path):
    """A sparse file of 1 GiB whose header length fits the file but exceeds 16 MiB: never read."""
    path = tmp_path / "big_header.safetensors"
    with open(path, "wb") as sink:
        sink.write(struct.pack("<Q", (1 << 30) - 8) + b"{")
        sink.truncate(1 << 30)
    result = _load_in_subprocess(str(path))
    assert "refused:" in result.stdout, result.stdout + result.stderr
    assert "corrupt header (header length" in result.stdout
    assert _peak_rss_mb(result.stdout) < 700


# ------------------------------------------------------------------------------ the mutation fuzz
def _check_fuzz(cases: int) -> dict:
    fuzz = _FUZZ
    result = fuzz.run_fuzz(cases=cases, seed=26, timeout=30.0)
    table = result["table"]
    totals = {outcome: sum(counts[outcome] for counts in table.values()) for outcome in fuzz.OUTCOMES}
    assert sum(totals.values()) == cases, totals
    assert totals["silent"] == totals["crash"] == totals["hang"] == 0, (fuzz.markdown(table), result["failures"])
    # every kind of mutation is refused at least once: the fuzz reaches each check
    assert all(counts["refused"] > 0 for kind, counts in table.items() if kind != "data_edit_rechecksummed"), table
    return totals


def test_fuzz_of_random_mutations_refuses_or_loads_the_truth():
    """About 100 mutations of every kind (see benchmarks/bench_memory_fuzz.py)."""
    _check_fuzz(104)


@pytest.mark.slow
def test_fuzz_of_2000_random_mutations_has_no_silent_load_crash_or_hang():
    totals = _check_fuzz(2000)
    assert totals["refused"] > 1500
