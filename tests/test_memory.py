"""LazyMemory: validation, derived memories, safetensors persistence, exploration (docs/design.md §3)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct

import pytest
import safetensors.torch
import torch

from lazyq_torch import memory_write
from lazyq_torch.memory import FORMAT_NAME, FORMAT_VERSION, LazyMemory, MemoryFileError, explore


def make_memory(n: int = 12, d: int = 6, seed: int = 0, counts: bool = True, device="cpu", metadata=None) -> LazyMemory:
    generator = torch.Generator().manual_seed(seed)
    actions = torch.stack([2 * torch.rand(n, generator=generator) - 1, torch.rand(n, generator=generator)], dim=1)
    return LazyMemory(
        situations=torch.rand(n, d, generator=generator).to(device),
        actions=actions.to(device),
        next_situations=torch.rand(n, d, generator=generator).to(device),
        utilities=torch.randint(-1, 2, (n,), generator=generator).to(device),
        counts=torch.randint(0, 20, (n,), generator=generator).to(device) if counts else None,
        metadata={"n_sectors": d // 2, "sensor_range": [1.0, 0.5], "exploration": {"n_steps": n, "seed": seed}}
        if metadata is None
        else metadata,
    )


def fields(memory: LazyMemory) -> dict:
    return dict(
        situations=memory.situations,
        actions=memory.actions,
        next_situations=memory.next_situations,
        utilities=memory.utilities,
        counts=memory.counts,
        metadata=memory.metadata,
    )


def bits(tensor: torch.Tensor) -> torch.Tensor:
    """Integer view of a tensor's bytes, for bit-identical comparisons."""
    tensor = tensor.cpu().contiguous()
    return tensor.view(torch.int32) if tensor.dtype == torch.float32 else tensor


_STORED_DTYPES = {
    torch.float32: "F32",
    torch.float16: "F16",
    torch.float64: "F64",
    torch.int8: "I8",
    torch.int16: "I16",
    torch.int32: "I32",
    torch.int64: "I64",
}


def checksums(tensors: dict, header: dict) -> dict:
    """The sha256 entries of a format-2 header, computed here independently of lazyq_torch.memory."""
    out = {}
    for name, tensor in tensors.items():
        described = f"{name}\0{_STORED_DTYPES[tensor.dtype]}\0{json.dumps(list(tensor.shape))}\0".encode()
        out[f"sha256_{name}"] = hashlib.sha256(described + tensor.contiguous().numpy().tobytes()).hexdigest()
    text = f"{header['format']}\0{header['format_version']}\0{header['metadata']}"
    out["sha256_metadata"] = hashlib.sha256(text.encode()).hexdigest()
    return out


def write_raw(path, tensors: dict, header: dict | None) -> None:
    """A safetensors file with these tensors and header; format-2 headers get correct checksums."""
    if header is not None and header.get("format_version") == FORMAT_VERSION and "metadata" in header:
        header = {**header, **checksums(tensors, header)}
    safetensors.torch.save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata=header)


def our_header(metadata: dict | None = None) -> dict:
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": json.dumps(metadata or {})}


def raw_tensors(memory: LazyMemory) -> dict:
    return {k: v for k, v in fields(memory).items() if k != "metadata" and v is not None}


# ---------------------------------------------------------------------------------------- construction
class TestConstruction:
    def test_converts_dtypes_and_keeps_device(self, device):
        memory = LazyMemory(
            situations=torch.zeros(3, 4, dtype=torch.float64, device=device),
            actions=[[0.0, 0.0], [1.0, 1.0], [-1.0, 0.5]],
            next_situations=torch.ones(3, 4, dtype=torch.float64, device=device),
            utilities=torch.tensor([1, 0, -1]),
            counts=torch.tensor([0, 3, 2]),
        )
        assert memory.situations.dtype == torch.float32 and memory.next_situations.dtype == torch.float32
        assert memory.actions.dtype == torch.float32
        assert memory.utilities.dtype == torch.int8 and memory.counts.dtype == torch.int16
        assert {t.device.type for t in raw_tensors(memory).values()} == {torch.device(device).type}
        assert memory.device.type == torch.device(device).type
        assert len(memory) == 3 and memory.dim == 4
        assert memory.metadata == {"n_entries": 3, "situation_dim": 4}
        assert memory.n_sectors is None

    @pytest.mark.parametrize(
        "change, message",
        [
            ({"situations": torch.zeros(4)}, r"situations must have shape \(N, D\)"),
            ({"actions": torch.zeros(4, 3)}, r"actions must have shape \(N, 2\)"),
            ({"actions": torch.zeros(3, 2)}, r"actions must have shape \(N, 2\)"),
            ({"next_situations": torch.zeros(4, 5)}, r"next_situations must have shape \(N, D\)"),
            ({"utilities": torch.zeros(4, 1)}, r"utilities must have shape \(N,\)"),
            ({"counts": torch.zeros(5)}, r"counts must have shape \(N,\)"),
            ({"situations": torch.full((4, 6), float("nan"))}, "situations must be finite"),
            ({"next_situations": torch.full((4, 6), float("inf"))}, "next_situations must be finite"),
            ({"actions": torch.tensor([[1.5, 0.5]] * 4)}, r"actions must lie in \[-1, 1\] x \[0, 1\]"),
            ({"actions": torch.tensor([[0.0, -0.1]] * 4)}, r"actions must lie in \[-1, 1\] x \[0, 1\]"),
            ({"utilities": torch.tensor([1, 0, 2, -1])}, r"utilities must hold only -1, 0 and 1"),
            ({"utilities": torch.tensor([1.0, 0.5, 0.0, -1.0])}, r"utilities must hold only -1, 0 and 1"),
            ({"counts": torch.tensor([0, -1, 2, 3])}, r"counts must lie in"),
            ({"counts": torch.tensor([0, 40000, 2, 3])}, r"counts must lie in"),
            ({"metadata": {"bad": object()}}, "metadata must be JSON-serialisable"),
            ({"metadata": {"x": float("nan")}}, "metadata must be JSON-serialisable"),
            ({"metadata": {"n_sectors": "16"}}, r"metadata\['n_sectors'\]"),
        ],
    )
    def test_rejects_invalid_fields(self, change, message):
        arguments = fields(make_memory(n=4))
        arguments.update(change)
        with pytest.raises(ValueError, match=message):
            LazyMemory(**arguments)

    def test_keyword_only(self):
        memory = make_memory(n=2)
        with pytest.raises(TypeError):
            LazyMemory(memory.situations, memory.actions, memory.next_situations, memory.utilities)  # type: ignore[misc]

    def test_metadata_is_json_normalised(self):
        memory = make_memory(n=3, metadata={"ranges": (1.0, 2.0), "range_tensor": torch.tensor([0.5, 1.0])})
        assert memory.metadata["ranges"] == [1.0, 2.0]
        assert memory.metadata["range_tensor"] == [0.5, 1.0]


# ---------------------------------------------------------------------------------------- derived memories
class TestDerived:
    def test_truncate_and_slicing(self, device):
        memory = make_memory(n=10, device=device)
        first = memory.truncate(4)
        assert len(first) == 4 and first.metadata["n_entries"] == 4
        assert torch.equal(first.situations, memory.situations[:4])
        assert torch.equal(first.counts, memory.counts[:4])
        assert first.n_sectors == memory.n_sectors
        assert len(memory.truncate(0)) == 0
        picked = memory[torch.tensor([9, 0])]
        assert torch.equal(picked.utilities, memory.utilities[[9, 0]])
        with pytest.raises(ValueError, match="truncate"):
            memory.truncate(11)

    def test_select_dims(self, device):
        memory = make_memory(n=5, d=8, device=device)
        targets = memory.select_dims(4)
        assert targets.dim == 4 and targets.metadata["situation_dim"] == 4
        assert torch.equal(targets.situations, memory.situations[:, :4])
        assert torch.equal(targets.next_situations, memory.next_situations[:, :4])
        assert torch.equal(targets.actions, memory.actions)
        with pytest.raises(ValueError, match="select_dims"):
            memory.select_dims(9)

    def test_keys(self, device):
        memory = make_memory(n=5, d=3, device=device)
        keys = memory.keys(action_weight=2.0)
        assert keys.shape == (5, 5) and keys.dtype == torch.float32 and keys.device == memory.device
        assert torch.equal(keys[:, :3], memory.situations)
        assert torch.equal(keys[:, 3:], 2.0 * memory.actions)

    def test_utility_fractions(self):
        memory = make_memory(n=5)
        memory = LazyMemory(**{**fields(memory), "utilities": torch.tensor([1, 0, 0, -1, 0])})
        assert memory.utility_fractions() == {"positive": 0.2, "null": 0.6, "negative": 0.2}
        with pytest.raises(ValueError, match="empty"):
            memory.truncate(0).utility_fractions()

    def test_to_device_round_trip(self, device):
        memory = make_memory(n=6)
        moved = memory.to(device)
        assert moved.device.type == torch.device(device).type
        assert moved.to("cpu") == memory


# ---------------------------------------------------------------------------------------- persistence
class TestSaveLoad:
    @pytest.mark.parametrize("with_counts", [True, False])
    def test_round_trip_is_bit_identical(self, tmp_path, device, with_counts):
        memory = make_memory(n=20, d=8, counts=with_counts, device=device)
        path = tmp_path / "memory.safetensors"
        memory.save(path)
        loaded = LazyMemory.load(path, device=device)
        assert loaded.device.type == torch.device(device).type
        assert loaded.metadata == memory.metadata
        assert (loaded.counts is None) == (not with_counts)
        for name, tensor in raw_tensors(memory).items():
            other = getattr(loaded, name)
            assert other.dtype == tensor.dtype and other.shape == tensor.shape
            assert torch.equal(bits(other), bits(tensor)), name
        assert loaded == memory
        assert os.listdir(tmp_path) == ["memory.safetensors"]

    def test_file_is_plain_safetensors_with_our_header(self, tmp_path):
        memory = make_memory(n=3)
        path = tmp_path / "m.safetensors"
        memory.save(str(path))
        with safetensors.safe_open(str(path), framework="pt") as handle:
            header = handle.metadata()
            assert set(handle.keys()) == {"situations", "actions", "next_situations", "utilities", "counts"}
        assert header["format"] == FORMAT_NAME and header["format_version"] == FORMAT_VERSION
        stored = json.loads(header["metadata"])
        assert stored["n_entries"] == 3 and stored["situation_dim"] == 6 and stored["n_sectors"] == 3

    def test_save_overwrites(self, tmp_path):
        path = tmp_path / "m.safetensors"
        make_memory(n=3, seed=1).save(path)
        second = make_memory(n=7, seed=2)
        second.save(path)
        assert LazyMemory.load(path) == second
        assert os.listdir(tmp_path) == ["m.safetensors"]

    def test_never_unpickles(self, tmp_path, monkeypatch):
        def forbidden(*args, **kwargs):
            raise AssertionError("torch.load must never be called")

        monkeypatch.setattr(torch, "load", forbidden)
        path = tmp_path / "m.safetensors"
        make_memory(n=4).save(path)
        LazyMemory.load(path)


class TestAtomicSave:
    @staticmethod
    def break_fsync(monkeypatch):
        """The save's fsync fails (a full disk): the temporary file holds the whole memory by then."""

        def broken_fsync(handle):
            raise OSError("disk full (simulated)")

        monkeypatch.setattr(memory_write.os, "fsync", broken_fsync)

    def test_interrupted_write_keeps_old_file(self, tmp_path, monkeypatch):
        path = tmp_path / "m.safetensors"
        old = make_memory(n=5, seed=1)
        old.save(path)
        self.break_fsync(monkeypatch)
        with pytest.raises(OSError, match="simulated"):
            make_memory(n=50, seed=2).save(path)
        monkeypatch.undo()
        assert os.listdir(tmp_path) == ["m.safetensors"]
        assert LazyMemory.load(path) == old

    def test_interrupted_write_of_new_file_leaves_nothing(self, tmp_path, monkeypatch):
        self.break_fsync(monkeypatch)
        with pytest.raises(OSError):
            make_memory(n=5).save(tmp_path / "new.safetensors")
        monkeypatch.undo()
        assert os.listdir(tmp_path) == []

    def test_a_failing_write_leaves_nothing(self, tmp_path, monkeypatch):
        """The write itself fails midway (an exception from the file object, e.g. EIO)."""
        calls = []

        def broken_fdopen(handle, *args, **kwargs):
            sink = open(handle, *args, **kwargs)
            real_write = sink.write

            def write(data):
                calls.append(len(data))
                if len(calls) == 2:
                    raise OSError("I/O error (simulated)")
                return real_write(data)

            sink.write = write
            return sink

        monkeypatch.setattr(memory_write.os, "fdopen", broken_fdopen)
        with pytest.raises(OSError, match="simulated"):
            make_memory(n=5).save(tmp_path / "new.safetensors")
        monkeypatch.undo()
        assert len(calls) == 2 and os.listdir(tmp_path) == []

    def test_failed_rename_keeps_old_file(self, tmp_path, monkeypatch):
        path = tmp_path / "m.safetensors"
        old = make_memory(n=5, seed=1)
        old.save(path)

        def broken_replace(src, dst):
            raise OSError("rename failed (simulated)")

        monkeypatch.setattr(memory_write.os, "replace", broken_replace)
        with pytest.raises(OSError, match="simulated"):
            make_memory(n=9, seed=3).save(path)
        monkeypatch.undo()
        assert os.listdir(tmp_path) == ["m.safetensors"]
        assert LazyMemory.load(path) == old


# ---------------------------------------------------------------------------------------- refusals
def refuse(path, reason: str):
    """Context manager: load must raise MemoryFileError naming the path and the reason."""
    return pytest.raises(MemoryFileError, match=re.escape(str(path)) + ".*" + reason)


class TestRefusals:
    def test_missing_file(self, tmp_path):
        path = tmp_path / "absent.safetensors"
        with pytest.raises(FileNotFoundError, match=re.escape(str(path))):
            LazyMemory.load(path)
        with refuse(path, "no such file"):
            LazyMemory.load(path)

    def test_directory(self, tmp_path):
        with refuse(tmp_path, "cannot read"):
            LazyMemory.load(tmp_path)

    def test_zero_length(self, tmp_path):
        path = tmp_path / "empty.safetensors"
        path.write_bytes(b"")
        with refuse(path, "empty file"):
            LazyMemory.load(path)

    @pytest.mark.parametrize("keep", [3, 8, 20, -1, -100])
    def test_truncated(self, tmp_path, keep):
        path = tmp_path / "m.safetensors"
        make_memory(n=30).save(path)
        data = path.read_bytes()
        path.write_bytes(data[:keep])
        with refuse(path, "truncated"):
            LazyMemory.load(path)

    @pytest.mark.parametrize(
        "payload, reason",
        [
            (struct.pack("<Q", 5) + b"{nope", "corrupt header"),
            (struct.pack("<Q", 2**40) + b"{}", "corrupt header"),
            (struct.pack("<Q", 4) + b"[1] ", "corrupt header"),
            (struct.pack("<Q", 2) + b"\xff\xfe", "corrupt header"),
            (struct.pack("<Q", 2) + b"{}", "not a lazy memory file"),
            (b"\x80\x04\x95" + b"pickle-like bytes" * 4, "corrupt header|truncated"),
        ],
    )
    def test_corrupt_header(self, tmp_path, payload, reason):
        path = tmp_path / "bad.safetensors"
        path.write_bytes(payload)
        with refuse(path, reason):
            LazyMemory.load(path)

    def test_trailing_garbage(self, tmp_path):
        path = tmp_path / "m.safetensors"
        make_memory(n=4).save(path)
        path.write_bytes(path.read_bytes() + b"\0\0\0\0")
        with refuse(path, "unexpected bytes"):
            LazyMemory.load(path)

    @pytest.mark.parametrize(
        "header, reason",
        [
            (None, "not a lazy memory file"),
            ({"format": "pt"}, "not a lazy memory file"),
            ({"format": "something.else", "format_version": "1", "metadata": "{}"}, "not a lazy memory file"),
            ({"format": FORMAT_NAME, "format_version": "3", "metadata": "{}"}, "unsupported format_version '3'"),
            ({"format": FORMAT_NAME, "format_version": "0.9", "metadata": "{}"}, "unsupported format_version"),
            ({"format": FORMAT_NAME, "metadata": "{}"}, "unsupported format_version None"),
            ({"format": FORMAT_NAME, "format_version": FORMAT_VERSION}, "no metadata"),
            ({"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": "{not json"}, "corrupt metadata"),
            ({"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": "[1, 2]"}, "corrupt metadata"),
            ({"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": '{"x": NaN}'}, "corrupt metadata"),
            (
                {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": '{"n_entries": 99}'},
                "inconsistent metadata",
            ),
            (
                {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": '{"situation_dim": 2}'},
                "inconsistent metadata",
            ),
        ],
    )
    def test_foreign_or_newer_header(self, tmp_path, header, reason):
        path = tmp_path / "foreign.safetensors"
        write_raw(path, raw_tensors(make_memory(n=4)), header)
        with refuse(path, reason):
            LazyMemory.load(path)

    @pytest.mark.parametrize("name", ["situations", "actions", "next_situations", "utilities"])
    def test_missing_tensor(self, tmp_path, name):
        path = tmp_path / "m.safetensors"
        tensors = raw_tensors(make_memory(n=4))
        del tensors[name]
        write_raw(path, tensors, our_header())
        with refuse(path, f"missing tensors \\['{name}'\\]"):
            LazyMemory.load(path)

    def test_unexpected_tensor(self, tmp_path):
        path = tmp_path / "m.safetensors"
        write_raw(path, {**raw_tensors(make_memory(n=4)), "q_values": torch.zeros(4)}, our_header())
        with refuse(path, "unexpected tensors"):
            LazyMemory.load(path)

    @pytest.mark.parametrize(
        "name, dtype",
        [
            ("situations", torch.float64),
            ("actions", torch.float16),
            ("next_situations", torch.int32),
            ("utilities", torch.int32),
            ("counts", torch.int64),
        ],
    )
    def test_wrong_dtype(self, tmp_path, name, dtype):
        path = tmp_path / "m.safetensors"
        tensors = raw_tensors(make_memory(n=4))
        tensors[name] = tensors[name].to(dtype)
        write_raw(path, tensors, our_header())
        with refuse(path, f"wrong dtype for {name}"):
            LazyMemory.load(path)

    @pytest.mark.parametrize(
        "name, shape",
        [
            ("actions", (3, 2)),
            ("actions", (4, 3)),
            ("next_situations", (4, 5)),
            ("utilities", (5,)),
            ("counts", (3,)),
            ("situations", (4, 0)),
        ],
    )
    def test_inconsistent_shapes(self, tmp_path, name, shape):
        path = tmp_path / "m.safetensors"
        tensors = raw_tensors(make_memory(n=4))
        tensors[name] = torch.zeros(shape, dtype=tensors[name].dtype)
        write_raw(path, tensors, our_header())
        with refuse(path, "inconsistent shapes"):
            LazyMemory.load(path)

    def test_wrong_rank(self, tmp_path):
        path = tmp_path / "m.safetensors"
        tensors = raw_tensors(make_memory(n=4))
        tensors["utilities"] = tensors["utilities"][:, None]
        write_raw(path, tensors, our_header())
        with refuse(path, "wrong shape for utilities"):
            LazyMemory.load(path)

    @pytest.mark.parametrize(
        "name, value, reason",
        [
            ("situations", float("nan"), "situations must be finite"),
            ("next_situations", float("-inf"), "next_situations must be finite"),
            ("actions", float("inf"), "actions must be finite"),
            ("actions", 3.0, "actions must lie in"),
            ("utilities", 2, "utilities must hold only -1, 0 and 1"),
            ("utilities", -128, "utilities must hold only -1, 0 and 1"),
            ("counts", -5, "counts must lie in"),
        ],
    )
    def test_invalid_values(self, tmp_path, name, value, reason):
        path = tmp_path / "m.safetensors"
        tensors = raw_tensors(make_memory(n=4))
        tensors[name] = tensors[name].clone()
        tensors[name].view(-1)[2] = value
        write_raw(path, tensors, our_header())
        with refuse(path, reason):
            LazyMemory.load(path)

    def test_edited_offsets(self, tmp_path):
        """A header whose byte ranges overlap or leave gaps is refused before decoding."""
        path = tmp_path / "m.safetensors"
        make_memory(n=4).save(path)
        data = path.read_bytes()
        (header_len,) = struct.unpack("<Q", data[:8])
        header = json.loads(data[8 : 8 + header_len])
        last = max(
            (name for name in header if name != "__metadata__"), key=lambda name: header[name]["data_offsets"][0]
        )
        start, end = header[last]["data_offsets"]
        assert start > 0
        header[last]["data_offsets"] = [0, end - start]  # overlaps the first tensor, leaves a gap at the end
        text = json.dumps(header).encode()
        path.write_bytes(struct.pack("<Q", len(text)) + text + data[8 + header_len :])
        with refuse(path, "corrupt data offsets"):
            LazyMemory.load(path)


# ---------------------------------------------------------------------------------------- exploration
class FakeSim:
    """A deterministic stand-in: situation components encode (step, env, robot)."""

    def __init__(self, n_envs=2, n_robots=3, dim=4, device="cpu"):
        self.n_envs, self.n_robots, self.n_targets, self.n_sectors = n_envs, n_robots, 5, dim // 2
        self.device = torch.device(device)
        self.sensor_range = torch.full((n_robots,), 0.5, device=self.device)
        self.arena_radius, self.static_targets, self.seed = 3.0, True, 7
        self.t = 0
        self.resets = 0
        self.rewards = [torch.tensor([1, -1]), torch.tensor([0, 1]), torch.tensor([-1, 0])]
        self.received_actions = []

    def _situations(self):
        e = torch.arange(self.n_envs, device=self.device)[:, None, None]
        r = torch.arange(self.n_robots, device=self.device)[None, :, None]
        c = torch.arange(2 * self.n_sectors, device=self.device)[None, None, :]
        return (self.t * 1000 + e * 100 + r * 10 + c).float() / 10000

    def reset(self):
        self.t, self.resets = 0, self.resets + 1
        return self._situations()

    def step(self, actions):
        self.received_actions.append(actions.clone())
        reward = self.rewards[self.t % 3].to(self.device)
        self.t += 1
        return type("Result", (), {"situations": self._situations(), "reward": reward, "count": reward + 2})()


class OutOfRangePolicy:
    def __init__(self):
        self.seen_sim = None

    def act(self, situations, sim=None):
        self.seen_sim = sim
        base = situations[..., :1].expand(*situations.shape[:-1], 2)
        return torch.cat([base[..., :1] * 50 - 3, base[..., 1:] * 50 - 1], dim=-1)


def test_explore_layout_with_fake_sim(device):
    sim, policy = FakeSim(device=device), OutOfRangePolicy()
    memory = explore(sim, policy, n_steps=4, situation_dim=3)
    steps, envs, robots = 4, 2, 3
    assert sim.resets == 1 and policy.seen_sim is sim
    assert len(memory) == steps * envs * robots and memory.dim == 3
    assert memory.device.type == torch.device(device).type
    grid = torch.stack(
        torch.meshgrid(torch.arange(steps), torch.arange(envs), torch.arange(robots), indexing="ij"), -1
    ).reshape(-1, 3)
    t, e, r = grid.unbind(-1)
    expected_first = (t * 1000 + e * 100 + r * 10).float() / 10000
    assert torch.allclose(memory.situations[:, 0].cpu(), expected_first)
    assert torch.allclose(memory.next_situations[:, 0].cpu(), expected_first + 0.1)
    rewards = torch.stack([sim.rewards[i % 3] for i in range(steps)])  # (T, E)
    assert torch.equal(memory.utilities.cpu(), rewards[t, e].to(torch.int8))
    assert torch.equal(memory.counts.cpu(), (rewards[t, e] + 2).to(torch.int16))
    executed = torch.stack(sim.received_actions).reshape(-1, 2).cpu()
    assert torch.equal(memory.actions.cpu(), executed)
    assert bool((executed[:, 0].abs() <= 1).all() and (executed[:, 1] >= 0).all() and (executed[:, 1] <= 1).all())
    assert memory.metadata["n_sectors"] == 2 and memory.metadata["situation_dim"] == 3
    assert memory.metadata["sensor_range"] == [0.5, 0.5, 0.5]
    exploration = memory.metadata["exploration"]
    assert exploration["n_steps"] == 4 and exploration["n_envs"] == 2 and exploration["n_robots"] == 3
    assert exploration["seed"] == 7 and exploration["static_targets"] is True and exploration["arena_radius"] == 3.0
    assert exploration["policy"]["class"] == "OutOfRangePolicy"


def test_explore_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_steps"):
        explore(FakeSim(), OutOfRangePolicy(), n_steps=0)
    with pytest.raises(ValueError, match="situation_dim"):
        explore(FakeSim(dim=4), OutOfRangePolicy(), n_steps=1, situation_dim=5)


class RecordingSim:
    """Delegates to a real simulator and records every StepResult."""

    def __init__(self, sim):
        self._sim = sim
        self.results = []

    def __getattr__(self, name):
        return getattr(self._sim, name)

    def reset(self, seed=None):
        self.results = []
        return self._sim.reset(seed)

    def step(self, actions):
        result = self._sim.step(actions)
        self.results.append(result)
        return result


@pytest.mark.parametrize("n_envs, n_robots", [(1, 1), (2, 4)], ids=["single_robot", "team"])
def test_explore_real_sim(device, n_envs, n_robots, tmp_path):
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    n_steps = 60
    sim = RecordingSim(CMOMMT(n_envs, n_robots, 8, arena_radius=1.5, seed=3, device=device))
    memory = explore(sim, RandomPolicy(0.05), n_steps)
    dim = 2 * sim.n_sectors
    assert len(memory) == n_steps * n_envs * n_robots and memory.dim == dim
    assert memory.device.type == torch.device(device).type
    rewards = torch.stack([result.reward for result in sim.results])  # (T, E)
    counts = torch.stack([result.count for result in sim.results])
    grid = memory.utilities.view(n_steps, n_envs, n_robots)
    assert torch.equal(grid, rewards[..., None].expand(-1, -1, n_robots).to(torch.int8))
    assert torch.equal(
        memory.counts.view(n_steps, n_envs, n_robots), counts[..., None].expand(-1, -1, n_robots).to(torch.int16)
    )
    situations = memory.situations.view(n_steps, n_envs, n_robots, dim)
    next_situations = memory.next_situations.view(n_steps, n_envs, n_robots, dim)
    assert torch.equal(next_situations[:-1], situations[1:])
    assert torch.equal(next_situations[-1], sim.results[-1].situations)
    assert memory.metadata["exploration"]["n_robots"] == n_robots
    assert len(memory.metadata["sensor_range"]) == n_robots
    collective = explore(sim, RandomPolicy(0.05), 5, situation_dim=dim // 2)
    assert collective.dim == dim // 2
    path = tmp_path / "explored.safetensors"
    memory.save(path)
    assert LazyMemory.load(path, device=device) == memory
