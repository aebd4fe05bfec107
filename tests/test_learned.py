"""The learned similarity (docs/beyond.md, "A learned similarity"): an embedding learned from the
memory alone, as a situation transform of the one lazy rule, on every path."""

from __future__ import annotations

import functools
from functools import partial
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from lazyq_torch import native
from lazyq_torch.aggregators import Aggregator
from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.config import ConfigError, validate
from lazyq_torch.lazy import kernel as decision_kernel
from lazyq_torch.lazy import learned
from lazyq_torch.lazy.learned import EMBEDDINGS, OBJECTIVES, QUANTUM, SCALES, LearnedEmbedding, embed_memory
from lazyq_torch.matchers import KernelMatcher, kernels
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT
from lazyq_torch.testing import check_policy

LEARNED_CONFIGS = sorted(p.stem for p in (Path(CONFIG_DIR) / "policy").glob("lazy_learned*.yaml"))
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
needs_kernels = pytest.mark.skipif(
    not (kernels.available() and decision_kernel.available()), reason="compiled kernels unavailable"
)
FAST = dict(train_steps=25, batch_size=64)


@pytest.fixture(scope="module")
def team_memory() -> LazyMemory:
    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 80)


@pytest.fixture(scope="module")
def single_robot_memory() -> LazyMemory:
    """One robot: its robots ring (components 16..31) is always zero."""
    return explore(CMOMMT(1, 1, 20, arena_radius=1.5, static_targets=True, seed=2), RandomPolicy(0.05), 300)


def situations_of(n_envs: int = 6, radius: float = 2.5, seed: int = 5) -> torch.Tensor:
    return CMOMMT(n_envs, 5, 8, arena_radius=radius, seed=seed).reset()


@functools.lru_cache(maxsize=None)
def policy_node(name: str, *overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=[f"policy={name}", *overrides]).policy


def from_config(name: str, memory: LazyMemory, matcher=None, **kwargs) -> LazyQPolicy:
    build = instantiate(policy_node(name), _partial_=True)
    if "aggregator" not in policy_node(name):  # the job's aggregator group (min), as the experiments give it
        kwargs.setdefault("aggregator", Aggregator("min"))
    return build(memory=memory, matcher="cdist" if matcher is None else matcher, seed=3, **kwargs)


def fresh_fit(spec: LearnedEmbedding, memory: LazyMemory, action_weight: float = 1.0):
    """Train without the process cache (a second fit really trains again)."""
    return spec._fit(memory, action_weight)


# ---------------------------------------------------------------------------------- learned from the memory
@pytest.mark.parametrize("embedding", EMBEDDINGS)
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_the_embedding_is_a_seeded_function_of_the_memory(embedding, objective, team_memory):
    dim = None if embedding == "ring" else 8
    spec = LearnedEmbedding(embedding=embedding, objective=objective, embedding_dim=dim, **FAST)
    first, second = fresh_fit(spec, team_memory), fresh_fit(spec, team_memory)
    queries = situations_of().reshape(-1, 32)
    assert torch.equal(first(queries), second(queries))
    assert torch.equal(first.loss, second.loss)
    other_seed = fresh_fit(
        LearnedEmbedding(embedding=embedding, objective=objective, embedding_dim=dim, seed=1, **FAST), team_memory
    )
    assert not torch.equal(first(queries), other_seed(queries))
    # another memory, another embedding: it is learned from the memory's tensors
    other_memory = team_memory[torch.arange(len(team_memory)).flip(0)[: len(team_memory) // 2]]
    assert not torch.equal(first(queries), fresh_fit(spec, other_memory)(queries))


def test_only_the_memory_tensors_matter(team_memory):
    """Metadata (what a file says about the exploration) never enters the embedding; the tensors do."""
    spec = LearnedEmbedding(objective="utility", **FAST)
    relabelled = team_memory._replace(metadata={"exploration": "anything", "n_sectors": 16})
    queries = situations_of().reshape(-1, 32)
    assert torch.equal(fresh_fit(spec, team_memory)(queries), fresh_fit(spec, relabelled)(queries))
    # (a sign flip of every utility is the same regression problem: permute them instead)
    permuted = team_memory._replace(utilities=team_memory.utilities.roll(1))
    assert not torch.equal(fresh_fit(spec, team_memory)(queries), fresh_fit(spec, permuted)(queries))


def test_the_cache_returns_what_training_gives_and_tells_memories_apart(team_memory):
    spec = LearnedEmbedding(objective="count", embedding_dim=8, **FAST)
    queries = situations_of().reshape(-1, 32)
    cached = spec.fit(team_memory)
    assert spec.fit(team_memory) is cached
    assert torch.equal(cached(queries), fresh_fit(spec, team_memory)(queries))
    changed = team_memory._replace(counts=team_memory.counts.flip(0))
    assert spec.fit(changed) is not cached


@pytest.mark.parametrize("embedding", EMBEDDINGS)
def test_components_the_memory_never_varied_do_not_move_the_embedding(embedding, single_robot_memory):
    """A single robot's memory has an empty robots ring: a test situation's robots must not count."""
    fitted = fresh_fit(
        LearnedEmbedding(
            embedding=embedding, objective="count", embedding_dim=None if embedding == "ring" else 12, **FAST
        ),
        single_robot_memory,
    )
    queries = situations_of().reshape(-1, 32)
    without_robots = queries.clone()
    without_robots[:, 16:] = 0
    assert (queries[:, 16:] > 0).any()
    assert torch.equal(fitted(queries), fitted(without_robots))


def toy_memory(n: int = 200, seed: int = 0) -> LazyMemory:
    """Two situation classes told apart by component 0 (0.3 or 0.35: the class) among noisy
    components 1..15 in [0, 1] that carry nothing: class 1 is followed by count 3, class 0 by 0."""
    g = torch.Generator().manual_seed(seed)
    label = torch.arange(n) % 2
    situations = torch.rand(n, 16, generator=g)
    situations[:, 0] = 0.3 + 0.05 * label
    actions = torch.stack((2 * torch.rand(n, generator=g) - 1, torch.rand(n, generator=g)), dim=1)
    return LazyMemory(
        situations=situations,
        actions=actions,
        next_situations=situations,
        utilities=torch.zeros(n, dtype=torch.int8),
        counts=(3 * label).to(torch.int16),
    )


@pytest.mark.parametrize("embedding", ["linear", "mlp"])  # a ring's kernel is the same at every bearing
def test_a_tiny_embedding_separates_two_situation_classes(embedding):
    """By L1 over raw components a query's nearest entry is of its class about half the time (the
    noise dominates); in a learned 1-d embedding (count objective) always, on fresh situations."""
    memory = toy_memory(400)
    queries = toy_memory(100, seed=1)
    query_class = queries.counts > 0

    def nearest_class(keys: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return memory.counts[torch.cdist(points, keys, p=1.0).argmin(1)] > 0

    raw = (nearest_class(memory.situations, queries.situations) == query_class).float().mean()
    fitted = fresh_fit(
        LearnedEmbedding(
            embedding=embedding, objective="count", embedding_dim=1, train_steps=300, batch_size=400, hidden_dim=16
        ),
        memory,
    )
    learned = (nearest_class(fitted(memory.situations), fitted(queries.situations)) == query_class).float().mean()
    assert raw < 0.75
    assert learned == 1.0
    # and the classes lie apart: every between-class distance exceeds every within-class one
    points = fitted(queries.situations)[:, 0]
    ones, zeros = points[query_class], points[~query_class]
    within = max(float(ones.max() - ones.min()), float(zeros.max() - zeros.min()))
    assert float((ones[:, None] - zeros[None, :]).abs().min()) > within


def test_a_ring_embedding_is_a_circular_convolution_started_at_the_raw_rings(single_robot_memory):
    """Rotating a situation's rings rotates its ring embedding (the same kernel at every bearing),
    and before training (one step of a negligible learning rate) it is the raw rings, rescaled."""
    fitted = fresh_fit(LearnedEmbedding(embedding="ring", objective="utility", **FAST), single_robot_memory)
    queries = situations_of().reshape(-1, 2, 16)
    rotated = queries.roll(3, dims=-1)
    mine = fitted(queries.reshape(-1, 32)).reshape(-1, 2, 16)
    theirs = fitted(rotated.reshape(-1, 32)).reshape(-1, 2, 16)
    assert torch.allclose(mine.roll(3, dims=-1), theirs, atol=2 * QUANTUM)
    barely = fresh_fit(
        LearnedEmbedding(embedding="ring", objective="utility", train_steps=1, learning_rate=1e-9), single_robot_memory
    )
    raw = single_robot_memory.situations
    scale = float(barely(raw[:1]).abs().sum() / raw[:1].abs().sum())
    assert torch.allclose(barely(raw), raw * scale, atol=2 * QUANTUM)
    with pytest.raises(ValueError, match="ring"):
        LearnedEmbedding(embedding="ring", embedding_dim=8, **FAST).fit(single_robot_memory)


def test_the_embedding_is_on_the_dyadic_grid_and_keeps_the_mean_distance(team_memory):
    fitted = fresh_fit(LearnedEmbedding(objective="utility", embedding_dim=8, **FAST), team_memory)
    points = fitted(team_memory.situations)
    assert points.dtype == torch.float32 and points.shape == (len(team_memory), 8)
    assert torch.equal(points, torch.round(points / QUANTUM) * QUANTUM)
    raw = torch.cdist(team_memory.situations, team_memory.situations, p=1.0).mean()
    embedded = torch.cdist(points, points, p=1.0).mean()
    assert abs(float(embedded / raw) - 1.0) < 0.1  # scale="input": the action weight keeps its meaning


# ---------------------------------------------------------------------------------- one rule, every path
@pytest.mark.parametrize("kernels_on", [True, False])
@pytest.mark.parametrize("name", LEARNED_CONFIGS)
def test_learned_configs_act_as_they_decide(name, kernels_on, team_memory):
    native.set_enabled(kernels_on)
    try:
        check_policy(lambda: from_config(name, team_memory), situations_of())
        policy = from_config(name, team_memory)
        policy.act(situations_of(1))
        assert policy.path == (
            "compiled" if kernels_on and kernels.available() and decision_kernel.available() else "torch"
        )
    finally:
        native.set_enabled(True)


@needs_kernels
@pytest.mark.parametrize("embedding_dim", [None, 3, 70])  # 70 > 64: the kernels' dense column path
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"situation_dim": 16},
        {"ring_smoothing": 2.0},
        {"utility": "count", "aggregator": "mean", "discount": 0.5, "n_sweeps": 2},
    ],
)
def test_compiled_equals_generic_and_torch_in_the_embedding(embedding_dim, options, team_memory):
    """The key is [phi(s), w a] of the embedding's dimension: the compiled call, the generic
    reference over kernel matchers and the reference without kernels give the same decisions and bounds."""
    spec = LearnedEmbedding(objective="utility", embedding_dim=embedding_dim, **FAST)
    queries = situations_of(8).reshape(-1, 32)
    compiled = LazyQPolicy(team_memory, situation_transform=spec, seed=3, **options)
    generic = LazyQPolicy(
        team_memory, matcher=partial(KernelMatcher), backend="torch", situation_transform=spec, seed=3, **options
    )
    native.set_enabled(False)
    try:
        torch_fused = LazyQPolicy(team_memory, situation_transform=spec, seed=3, **options)
        out_torch = torch_fused.decide(queries)
        assert torch_fused.path == "torch"
    finally:
        native.set_enabled(True)
    out_compiled, out_generic = compiled.decide(queries), generic.decide(queries)
    assert compiled.path == "compiled" and generic.path == "torch"
    d = team_memory.dim if options.get("situation_dim") is None else 16
    assert compiled.embedding.input_dim == d
    assert compiled.backend.memory.dim == (d if embedding_dim is None else embedding_dim)
    for out in (out_generic, out_torch):
        assert torch.equal(out_compiled[0], out[0]) and torch.equal(out_compiled[1], out[1])


def test_the_matchers_search_the_embedding(team_memory):
    """The decision equals the paper's rule run on an explicitly embedded memory and queries."""
    spec = LearnedEmbedding(objective="transition", embedding_dim=6, **FAST)
    policy = LazyQPolicy(team_memory, situation_transform=spec, seed=3)
    fitted = spec.fit(team_memory)
    plain = LazyQPolicy(embed_memory(team_memory, fitted), seed=3)
    queries = situations_of(4).reshape(-1, 32)
    mine, reference = policy.decide(queries), plain.decide(fitted(queries))
    assert torch.equal(mine[0], reference[0]) and torch.equal(mine[1], reference[1])
    assert policy.memory.dim == 32  # the policy takes raw situations; only the matchers see phi


@pytest.mark.parametrize("device", DEVICES)
def test_device_agnostic(device, team_memory):
    spec = LearnedEmbedding(objective="utility", embedding_dim=8, **FAST)
    policy = LazyQPolicy(team_memory.to(device), situation_transform=spec, seed=3)
    actions = policy.act(situations_of().to(device))
    assert actions.device.type == device and actions.shape == (6, 5, 2)
    cpu = fresh_fit(spec, team_memory)(situations_of().reshape(-1, 32))
    here = policy.embedding(situations_of().reshape(-1, 32).to(device)).cpu()
    assert (here - cpu).abs().max() < 1e-3


# ---------------------------------------------------------------------------------- configuration
def test_every_learned_config_is_in_the_beyond_study():
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=beyond"])
    assert set(LEARNED_CONFIGS) <= set(cfg.experiment.variants)
    for name in LEARNED_CONFIGS:
        assert cfg.experiment.variants[name].situation_transform._target_.endswith("LearnedEmbedding")


@pytest.mark.parametrize("key, options", [("embedding", EMBEDDINGS), ("objective", OBJECTIVES), ("scale", SCALES)])
def test_the_config_accepts_every_option_of_the_code(key, options):
    """The config keeps no list of its own: LearnedEmbedding checks its options, every one is accepted."""
    for value in options:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose(
                config_name="config", overrides=["policy=lazy_learned", f"policy.situation_transform.{key}={value}"]
            )
        validate(cfg)


@pytest.mark.parametrize(
    "override, key",
    [
        ("policy.situation_transform.train_steps=0", "policy.situation_transform.train_steps"),
        ("policy.situation_transform.objective=reward", "policy.situation_transform.objective"),
        ("policy.situation_transform.embedding_dim=0", "policy.situation_transform.embedding_dim"),
        ("policy.situation_transform.learning_rate=0", "policy.situation_transform.learning_rate"),
        ("policy.situation_transform.discount=1.0", "policy.situation_transform.discount"),
        ("policy.situation_transform.embedding=cnn", "policy.situation_transform.embedding"),
    ],
)
def test_bad_config_values_name_their_key_and_range(override, key):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["policy=lazy_learned", override])
    with pytest.raises(ConfigError, match=rf"^{key}=.* is not allowed: must be "):
        validate(cfg)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"embedding": "cnn"}, "embedding must be one of"),
        ({"objective": "reward"}, "objective must be one of"),
        ({"embedding_dim": 0}, r"embedding_dim must be an integer >= 1"),
        ({"train_steps": 0}, "train_steps"),
        ({"learning_rate": -1.0}, r"learning_rate must be a number in \(0, inf\)"),
        ({"discount": 1.0}, r"discount must be a number in \[0, 1\)"),
        ({"scale": "none"}, "scale must be one of"),
    ],
)
def test_bad_constructor_values_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LearnedEmbedding(**kwargs)


def test_a_transform_may_be_given_as_its_options(team_memory):
    """As JSON options do (examples/beyond_probe.py --variant '{"situation_transform": {...}}')."""
    options = {"objective": "utility", "embedding_dim": 8, **FAST}
    mine = LazyQPolicy(team_memory, situation_transform=options, seed=3)
    theirs = LazyQPolicy(team_memory, situation_transform=LearnedEmbedding(**options), seed=3)
    queries = situations_of(2).reshape(-1, 32)
    assert mine.embedding.spec == LearnedEmbedding(**options)
    assert torch.equal(mine.decide(queries)[0], theirs.decide(queries)[0])


def test_a_transform_must_be_a_learned_embedding(team_memory):
    with pytest.raises(TypeError, match="situation_transform"):
        LazyQPolicy(team_memory, situation_transform=lambda s: s)


def test_objectives_that_need_counts_say_so(team_memory):
    without = LazyMemory(
        situations=team_memory.situations,
        actions=team_memory.actions,
        next_situations=team_memory.next_situations,
        utilities=team_memory.utilities,
    )
    with pytest.raises(ValueError, match="counts"):
        LearnedEmbedding(objective="count", **FAST).fit(without)
    LearnedEmbedding(objective="utility", **FAST).fit(without)  # the sign utility is always there
    assert learned.memory_digest(without) != learned.memory_digest(team_memory)
