"""Random mutations of memory files: each is refused clearly or loads what the file truly holds.

Three valid files (N = 6 with counts, N = 9 without, and an empty memory N = 0) are mutated at
random: bit flips, byte XORs in the header or the data, inserted, deleted, truncated and appended
bytes, random header lengths, edits of the header's JSON (shapes, offsets, dtypes, entries,
format fields, metadata text, checksums) with and without the checksums recomputed, data edits
with recomputed checksums, metadata nested 1 to 1,000 levels deep with recomputed checksums, and
splices of two files. Each case is written to a file and loaded by ``LazyMemory.load`` in a worker
process, and counted as

* **refused**: a ``MemoryFileError`` whose message names the path;
* **identical**: loaded, bit for bit the original memory (a no-op mutation, such as a flip of a
  padding space into another JSON whitespace, or a splice that rebuilt a whole file);
* **valid rewrite**: loaded, and the file is a well-formed memory file whose checksums, computed
  here independently of lazyq_torch, match its content (an edit with recomputed checksums that
  stayed consistent: the checksums detect corruption, they are not a signature), and the memory
  equals that content as ``safetensors`` decodes it;
* **silent**: loaded, any other content (must be 0);
* **crash**: any other exception, or the worker died (must be 0);
* **hang**: no answer within the per-case time limit (must be 0).

A case's mutation depends only on the seed and its index, so a worker that dies or hangs is
replaced and the run goes on with the next case.

Usage::

    python benchmarks/bench_memory_fuzz.py [--cases 2000] [--seed 26] [--timeout 10]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import queue
import random
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTCOMES = ("refused", "identical", "valid_rewrite", "silent", "crash", "hang")
KINDS = (
    "bit_flips",
    "xor_header",
    "xor_data",
    "insert",
    "delete",
    "truncate",
    "extend",
    "header_length",
    "header_edit",
    "header_edit_rechecksummed",
    "data_edit_rechecksummed",
    "deep_metadata_rechecksummed",
    "splice",
)
NAMES = ("situations", "actions", "next_situations", "utilities", "counts")
DTYPES = ("F32", "I8", "I16", "F64", "I32", "BF16", "U8", "XX")


# ---------------------------------------------------------------------------------- the files
def base_memories():
    """The three valid memories that are mutated."""
    import torch

    from lazyq_torch.memory import LazyMemory

    def memory(n, d, seed, counts):
        generator = torch.Generator().manual_seed(seed)
        actions = torch.stack([2 * torch.rand(n, generator=generator) - 1, torch.rand(n, generator=generator)], 1)
        return LazyMemory(
            situations=torch.rand(n, d, generator=generator),
            actions=actions,
            next_situations=torch.rand(n, d, generator=generator),
            utilities=torch.randint(-1, 2, (n,), generator=generator),
            counts=torch.randint(0, 20, (n,), generator=generator) if counts else None,
            metadata={
                "n_sectors": 2,
                "sensor_range": [1.0, 0.5],
                "note": 'a "quoted" \\ text',
                "exploration": {"seed": seed, "policy": {"class": "RandomPolicy"}},
            },
        )

    return [memory(6, 4, 1, True), memory(9, 3, 2, False), memory(0, 4, 3, True)]


def split(data: bytes) -> tuple[dict, bytes]:
    (header_len,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + header_len]), data[8 + header_len :]


def join(header: dict, body: bytes) -> bytes:
    text = json.dumps(header).encode()
    return struct.pack("<Q", len(text)) + text + body


def reference_checksums(header: dict, body: bytes) -> dict:
    """The sha256 entries that the header's tensors and metadata call for (the documented scheme,
    written here without lazyq_torch); entries that do not describe a slice of the body are skipped."""
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or not isinstance(info, dict):
            continue
        try:
            start, end = info["data_offsets"]
            described = f"{name}\0{info['dtype']}\0{json.dumps(list(info['shape']))}\0".encode()
        except (KeyError, TypeError, ValueError):
            continue
        if isinstance(start, int) and isinstance(end, int) and 0 <= start <= end <= len(body):
            out[f"sha256_{name}"] = hashlib.sha256(described + body[start:end]).hexdigest()
    metadata = header.get("__metadata__")
    if isinstance(metadata, dict) and all(
        isinstance(metadata.get(k), str) for k in ("format", "format_version", "metadata")
    ):
        text = f"{metadata['format']}\0{metadata['format_version']}\0{metadata['metadata']}"
        out["sha256_metadata"] = hashlib.sha256(text.encode()).hexdigest()
    return out


def rechecksummed(header: dict, body: bytes) -> bytes:
    metadata = header.get("__metadata__")
    if isinstance(metadata, dict):
        for key, value in reference_checksums(header, body).items():
            if key in metadata:
                metadata[key] = value
    return join(header, body)


# ---------------------------------------------------------------------------------- mutations
def _deep(depth: int, rng: random.Random):
    value = rng.choice([1, "x", None, [], {}])
    for _ in range(depth - 1):
        value = {"a": value} if rng.random() < 0.5 else [value]
    return value if isinstance(value, dict) and depth > 0 else {"deep": value}


def _edit_header(header: dict, rng: random.Random) -> None:
    """One or two random edits of a parsed header, in place."""
    tensors = [name for name in header if name != "__metadata__"]
    metadata = header.setdefault("__metadata__", {})
    for _ in range(rng.choice([1, 1, 2])):
        what = rng.randrange(14)
        name = rng.choice(tensors) if tensors else "situations"
        info = header.get(name) if isinstance(header.get(name), dict) else {}
        if what == 0 and "shape" in info:
            shape = list(info["shape"])
            choice = rng.randrange(6)
            if choice == 0 and shape:
                shape[rng.randrange(len(shape))] += rng.choice([-1, 1, 2])
            elif choice == 1:
                shape = shape[::-1]
            elif choice == 2:
                shape.append(rng.choice([0, 1, 2]))
            elif choice == 3:
                shape = shape[:-1]
            elif choice == 4 and shape:
                shape[0] = rng.choice([-1, 10**12, 2**63, 1.5, "6", True])
            else:
                shape = rng.choice([None, 3, "x", {}])
            info["shape"] = shape
        elif what == 1 and "data_offsets" in info:
            start, end = info["data_offsets"]
            choice = rng.randrange(5)
            info["data_offsets"] = (
                [start + 1, end + 1],
                [end, start],
                [start, end + rng.choice([-4, -1, 1, 4])],
                [0, 2**64],
                [-1, end],
            )[choice]
        elif what == 2 and len(tensors) >= 2:
            a, b = rng.sample(tensors, 2)
            field = rng.choice(["data_offsets", "shape", "dtype"])
            header[a][field], header[b][field] = header[b].get(field), header[a].get(field)
        elif what == 3 and info:
            info["dtype"] = rng.choice(DTYPES)
        elif what == 4 and tensors:
            del header[name]
        elif what == 5:
            header[rng.choice(["q_values", "extra", "counts"])] = {"dtype": "F32", "shape": [0], "data_offsets": [0, 0]}
        elif what == 6:
            metadata["format"] = rng.choice(["pt", "lazyq_torch.memory2", "", None])
        elif what == 7:
            metadata["format_version"] = rng.choice(["1", "3", "", "2 ", None])
        elif what == 8 and metadata:
            del metadata[rng.choice(sorted(metadata))]
        elif what == 9:
            metadata[rng.choice(["extra", "sha256_extra", "sha256_q"])] = "0" * 64
        elif what == 10 and isinstance(metadata.get("metadata"), str):
            try:
                stored = json.loads(metadata["metadata"])
            except ValueError:
                stored = {}
            choice = rng.randrange(6)
            if choice == 0 and isinstance(stored, dict):
                stored["n_sectors"] = rng.choice([1, 3, 0, -1, "2", None])
            elif choice == 1 and isinstance(stored, dict):
                stored["n_entries"] = rng.choice([0, 5, 6, 9, 10])
            elif choice == 2 and isinstance(stored, dict):
                stored["situation_dim"] = rng.choice([1, 3, 4, 5])
            elif choice == 3 and isinstance(stored, dict):
                stored["added"] = {"value": rng.random()}
            metadata["metadata"] = (
                json.dumps(stored, sort_keys=True),
                json.dumps(stored),
                "[1, 2]",
                '{"x": NaN}',
                "{not json",
                '{"a": 1, "a": 2}',
            )[choice]
        elif what == 11:
            keys = [key for key in metadata if key.startswith("sha256_")]
            if keys:
                metadata[rng.choice(keys)] = rng.choice(
                    [hashlib.sha256(b"x").hexdigest(), "0" * 63, "Z" * 64, metadata[rng.choice(keys)]]
                )
        elif what == 12:
            header[name] = rng.choice([[1, 2], "x", None, {"dtype": "F32"}, {**info, "extra": 1}])
        else:
            header["__metadata__"] = rng.choice([None, [], "x", {"format": 1}])
            metadata = {}


def mutate(bases: list[bytes], rng: random.Random, kind: str) -> tuple[bytes, list[int]]:
    """A mutated file and the bases whose content counts as identical."""
    source = rng.randrange(len(bases))
    valid = bases[source]
    header_end = 8 + struct.unpack("<Q", valid[:8])[0]
    payload = bytearray(valid)
    if kind == "bit_flips":
        for _ in range(rng.randrange(1, 4)):
            payload[rng.randrange(len(payload))] ^= 1 << rng.randrange(8)
    elif kind == "xor_header":
        payload[rng.randrange(header_end)] ^= rng.randrange(1, 256)
    elif kind == "xor_data":
        if header_end < len(payload):
            payload[rng.randrange(header_end, len(payload))] ^= rng.randrange(1, 256)
        else:  # the empty memory has no data: its last header byte
            payload[-1] ^= rng.randrange(1, 256)
    elif kind == "insert":
        position = rng.randrange(len(payload) + 1)
        payload[position:position] = rng.randbytes(rng.choice([1, 2, 4, 8, rng.randrange(1, 64)]))
    elif kind == "delete":
        position = rng.randrange(len(payload))
        del payload[position : position + rng.choice([1, 4, 8, rng.randrange(1, 64)])]
    elif kind == "truncate":
        del payload[rng.randrange(len(payload)) :]
    elif kind == "extend":
        payload += rng.choice([b"\0", b" ", rng.randbytes(rng.randrange(1, 64)), valid])
    elif kind == "header_length":
        value = rng.choice(
            [0, 1, 7, header_end - 9, header_end - 7, header_end, len(payload), 2**24 + 1, 2**63, rng.randrange(2**64)]
        )
        payload[:8] = struct.pack("<Q", max(0, value))
    elif kind in ("header_edit", "header_edit_rechecksummed"):
        header, body = split(valid)
        _edit_header(header, rng)
        payload = join(header, body) if kind == "header_edit" else rechecksummed(header, body)
    elif kind == "data_edit_rechecksummed":
        header, body = split(valid)
        body = bytearray(body)
        for _ in range(rng.randrange(1, 4) if body else 0):
            body[rng.randrange(len(body))] ^= 1 << rng.randrange(8)
        if rng.random() < 0.3 and isinstance(header.get("__metadata__"), dict):
            stored = json.loads(header["__metadata__"]["metadata"])
            stored["edited"] = rng.randrange(1000)
            header["__metadata__"]["metadata"] = json.dumps(stored, sort_keys=True)
        payload = rechecksummed(header, bytes(body))
    elif kind == "deep_metadata_rechecksummed":
        header, body = split(valid)
        depth = rng.choice([rng.randrange(1, 1001), rng.randrange(95, 106), rng.randrange(500, 991)])
        header["__metadata__"]["metadata"] = json.dumps(_deep(depth, rng))
        payload = rechecksummed(header, body)
    elif kind == "splice":
        other = rng.randrange(len(bases))
        cut_a, cut_b = rng.randrange(len(valid) + 1), rng.randrange(len(bases[other]) + 1)
        if rng.random() < 0.3:  # the same cut in both: a header of one, the data of the other
            cut_a = cut_b = min(header_end, len(bases[other]))
        return valid[:cut_a] + bases[other][cut_b:], [source, other]
    else:
        raise ValueError(f"unknown mutation kind {kind!r}")
    return bytes(payload), [source]


def case(seed: int, index: int, bases: list[bytes]) -> tuple[str, bytes, list[int]]:
    rng = random.Random(f"{seed}-{index}")
    kind = KINDS[index % len(KINDS)]
    payload, sources = mutate(bases, rng, kind)
    return kind, payload, sources


# ---------------------------------------------------------------------------------- the worker
def identical(a, b) -> bool:
    import torch

    if a.metadata != b.metadata or (a.counts is None) != (b.counts is None):
        return False
    for name in NAMES:
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            continue
        if x.dtype != y.dtype or x.shape != y.shape:
            return False
        if x.dtype == torch.float32:
            x, y = x.view(torch.int32), y.view(torch.int32)
        if not torch.equal(x, y):
            return False
    return True


def faithful(payload: bytes, loaded) -> bool:
    """Whether ``payload`` is a well-formed memory file (checked here, independently of lazyq_torch)
    whose content, decoded by safetensors, is ``loaded``."""
    import safetensors.torch
    import torch

    try:
        header, body = split(payload)
        tensors = safetensors.torch.load(payload)
        metadata = header["__metadata__"]
        if metadata["format"] != "lazyq_torch.memory" or metadata["format_version"] != "2":
            return False
        expected = reference_checksums(header, body)
        if set(expected) != {key for key in metadata if key.startswith("sha256_")}:
            return False
        if any(metadata[key] != value for key, value in expected.items()):
            return False
        stored = json.loads(metadata["metadata"])
        n, d = tensors["situations"].shape
        stored.update(n_entries=n, situation_dim=d)
    except Exception:  # anything the reference cannot decode is not a well-formed file
        return False
    if stored != loaded.metadata or set(tensors) != {name for name in NAMES if getattr(loaded, name) is not None}:
        return False
    for name, tensor in tensors.items():
        mine = getattr(loaded, name)
        if tensor.dtype != mine.dtype or tensor.shape != mine.shape:
            return False
        if tensor.dtype == torch.float32:
            tensor, mine = tensor.view(torch.int32), mine.view(torch.int32)
        if not torch.equal(tensor, mine):
            return False
    return True


def worker(seed: int, start: int, cases: int, directory: str) -> None:
    """Run cases start.. in this process, one line per event on stdout."""
    from lazyq_torch.memory import LazyMemory, MemoryFileError

    memories = base_memories()
    bases = []
    for i, memory in enumerate(memories):
        path = os.path.join(directory, f"base{i}.safetensors")
        memory.save(path)
        bases.append(Path(path).read_bytes())
    path = os.path.join(directory, "case.safetensors")
    print("ready", flush=True)
    for index in range(start, cases):
        kind, payload, sources = case(seed, index, bases)
        Path(path).write_bytes(payload)
        print(f"begin {index} {kind}", flush=True)
        detail = ""
        try:
            loaded = LazyMemory.load(path)
        except MemoryFileError as err:
            outcome = "refused" if path in str(err) else "crash"
            detail = "" if outcome == "refused" else f"MemoryFileError without the path: {err}"
        except Exception as err:  # a crash: anything but a clear refusal
            outcome, detail = "crash", f"{type(err).__name__}: {str(err)[:300]}"
        else:
            if any(identical(loaded, memories[s]) for s in sources):
                outcome = "identical"
            elif faithful(payload, loaded):
                outcome = "valid_rewrite"
            else:
                outcome, detail = "silent", f"loaded {loaded!r} from {len(payload)} bytes"
        print(f"end {index} {outcome} {json.dumps(detail)}", flush=True)


# ---------------------------------------------------------------------------------- the driver
def run_fuzz(cases: int = 2000, seed: int = 26, timeout: float = 10.0, startup_timeout: float = 300.0) -> dict:
    """Run ``cases`` mutations in worker processes.

    Returns:
        ``{"table": {kind: {outcome: count}}, "failures": [(index, kind, outcome, detail)], "seconds": float}``.
    """
    table = {kind: dict.fromkeys(OUTCOMES, 0) for kind in KINDS}
    failures = []
    began = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    with tempfile.TemporaryDirectory(prefix="lazyq_fuzz_") as directory:
        start = 0
        while start < cases:
            errors = tempfile.TemporaryFile("w+")  # a file: a full pipe would block the worker
            process = subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--worker",
                    "--seed",
                    str(seed),
                    "--start",
                    str(start),
                    "--cases",
                    str(cases),
                    "--dir",
                    directory,
                ],
                stdout=subprocess.PIPE,
                stderr=errors,
                text=True,
                env=env,
            )
            lines: queue.Queue = queue.Queue()
            threading.Thread(
                target=lambda: [lines.put(line) for line in process.stdout] + [lines.put(None)], daemon=True
            ).start()
            try:
                first = lines.get(timeout=startup_timeout)
            except queue.Empty:
                first = None
            if first is None or first.strip() != "ready":
                process.kill()
                raise RuntimeError(f"the fuzz worker did not start: {_tail(errors)}")
            index, kind = start, KINDS[start % len(KINDS)]
            while True:
                try:
                    line = lines.get(timeout=timeout)
                except queue.Empty:
                    table[kind]["hang"] += 1
                    failures.append((index, kind, "hang", f"no answer within {timeout} s"))
                    process.kill()
                    break
                if line is None:  # the worker died during a case, or finished
                    process.wait()
                    if index < cases:
                        table[kind]["crash"] += 1
                        failures.append(
                            (index, kind, "crash", f"worker exited with {process.returncode}: {_tail(errors)}")
                        )
                    break
                event, number, rest = line.rstrip("\n").split(" ", 2)
                if event == "begin":
                    index, kind = int(number), rest
                    continue
                outcome, detail = rest.split(" ", 1)
                table[kind][outcome] += 1
                if outcome in ("silent", "crash"):
                    failures.append((index, kind, outcome, json.loads(detail)))
                index = int(number) + 1
                if index < cases:
                    kind = KINDS[index % len(KINDS)]
            process.wait()
            errors.close()
            start = index + 1 if index < cases else cases
    return {"table": table, "failures": failures, "seconds": time.perf_counter() - began}


def _tail(errors) -> str:
    errors.seek(0)
    return errors.read()[-1000:]


def markdown(table: dict) -> str:
    columns = ("kind", "cases", *OUTCOMES)
    rows = [[kind, sum(counts.values()), *(counts[o] for o in OUTCOMES)] for kind, counts in table.items()]
    totals = ["**all**", *(sum(row[i] for row in rows) for i in range(1, len(columns)))]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in [*rows, totals]]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=26)
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per case before it counts as a hang")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        sys.path.insert(0, str(ROOT))
        worker(args.seed, args.start, args.cases, args.dir)
        return
    result = run_fuzz(args.cases, args.seed, args.timeout)
    print(
        f"{args.cases} mutations of memory files (seed {args.seed}, {args.timeout:g} s per case), "
        f"{result['seconds']:.1f} s\n"
    )
    print(markdown(result["table"]))
    for failure in result["failures"][:20]:
        print("FAILURE", *failure)
    bad = sum(counts[o] for counts in result["table"].values() for o in ("silent", "crash", "hang"))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
