"""CMOMMT.reset(mask=...): per-environment reset that keeps batch-independence (issue 16, item 1)."""

from __future__ import annotations

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.sim import CMOMMT

WORLD = dict(n_robots=3, n_targets=4, arena_radius=2.0, seed=11)
STATE = ("robot_pos", "robot_heading", "target_pos", "target_heading", "target_speed", "observed", "count")


@pytest.fixture(params=["kernels", "torch"])
def backend(request):
    """The compiled hash and sensing kernels, or torch alone (the two must agree bit for bit)."""
    native.set_enabled(request.param == "kernels")
    try:
        yield request.param
    finally:
        native.set_enabled(True)


def random_actions(n_envs: int, n_robots: int, step: int, device) -> torch.Tensor:
    generator = torch.Generator().manual_seed(step)
    actions = torch.rand(n_envs, n_robots, 2, generator=generator)
    actions[..., 0] = 2.0 * actions[..., 0] - 1.0
    return actions.to(device)


def run(sim: CMOMMT, n_steps: int) -> None:
    for step in range(n_steps):
        sim.step(random_actions(sim.n_envs, sim.n_robots, step, sim.device))


def state_of(sim: CMOMMT, envs) -> dict[str, torch.Tensor]:
    index = torch.as_tensor(envs, device=sim.device)
    values = {name: getattr(sim, name)[index] for name in STATE}
    values["situations"] = sim.situations()[index]
    return values


def assert_same_state(first: dict, second: dict) -> None:
    for name in first:
        assert torch.equal(first[name], second[name]), name


def test_masked_reset_gives_the_full_batch_state_of_that_episode(device, backend):
    sim = CMOMMT(n_envs=5, device=device, **WORLD)
    sim.reset()
    run(sim, 12)
    kept = state_of(sim, [0, 2, 4])
    mask = torch.tensor([False, True, False, True, False], device=device)
    situations = sim.reset(mask=mask)

    reference = CMOMMT(n_envs=5, device=device, **WORLD)
    reference.reset()
    reference.reset()  # episode 1 for every environment
    assert sim.env_episode.tolist() == [0, 1, 0, 1, 0]
    assert_same_state(state_of(sim, [1, 3]), state_of(reference, [1, 3]))
    assert_same_state(state_of(sim, [0, 2, 4]), kept)  # the others are untouched
    assert torch.equal(situations, sim.situations())
    assert sim.t == 12 and sim.episode == 0  # the batch's step streams go on


def test_masked_reset_is_batch_independent(device, backend):
    # Global environment 3 reset alone (a batch of one, env_offset=3), reset inside a batch of two
    # (environments 2 and 3) and reset in a full batch of six: one state.
    full = CMOMMT(n_envs=6, device=device, **WORLD)
    full.reset()
    full.reset(mask=torch.tensor([False, False, True, True, False, True], device=device))
    pair = CMOMMT(n_envs=2, env_offset=2, device=device, **WORLD)
    pair.reset()
    run(pair, 3)
    pair.reset(mask=torch.tensor([False, True], device=device))
    alone = CMOMMT(n_envs=1, env_offset=3, device=device, **WORLD)
    alone.reset()
    alone.reset()
    assert_same_state(state_of(full, [3]), state_of(pair, [1]))
    assert_same_state(state_of(full, [3]), state_of(alone, [0]))


def test_masked_reset_state_does_not_depend_on_the_backend(device):
    results = []
    for enabled in (True, False):
        native.set_enabled(enabled)
        try:
            sim = CMOMMT(n_envs=4, device=device, **WORLD)
            sim.reset()
            run(sim, 5)
            sim.reset(mask=torch.tensor([True, False, True, False], device=device))
            results.append(state_of(sim, [0, 1, 2, 3]))
        finally:
            native.set_enabled(True)
    assert_same_state(*results)


def test_episode_counters_never_repeat_an_initial_state(device):
    sim = CMOMMT(n_envs=3, device=device, **WORLD)
    sim.reset()
    starts = [sim.robot_pos.clone()]
    sim.reset(mask=torch.tensor([True, False, False], device=device))
    starts.append(sim.robot_pos.clone())
    sim.reset(mask=torch.tensor([True, False, False], device=device))
    starts.append(sim.robot_pos.clone())
    assert sim.env_episode.tolist() == [2, 0, 0]
    sim.reset()  # numbered after every episode seen: 3, not 1 (environment 0 had episode 1 already)
    starts.append(sim.robot_pos.clone())
    assert sim.episode == 3 and sim.env_episode.tolist() == [3, 3, 3] and sim.t == 0
    first_env = [start[0] for start in starts]
    for i in range(len(first_env)):
        for j in range(i):
            assert not torch.equal(first_env[i], first_env[j]), (i, j)
    reference = CMOMMT(n_envs=3, device=device, **WORLD)
    for _ in range(4):
        reference.reset()
    assert torch.equal(sim.robot_pos, reference.robot_pos)  # episode 3 of the seed


def test_mask_of_every_environment_is_a_full_reset(device):
    sim = CMOMMT(n_envs=3, device=device, **WORLD)
    sim.reset()
    run(sim, 4)
    situations = sim.reset(mask=torch.ones(3, 1, dtype=torch.bool, device=device))  # TorchRL's (E, 1) "_reset"
    reference = CMOMMT(n_envs=3, device=device, **WORLD)
    reference.reset()
    assert torch.equal(situations, reference.reset())
    assert sim.t == 0 and sim.episode == 1 and sim.env_episode.tolist() == [1, 1, 1]
    # Nothing selected: nothing changes.
    before = state_of(sim, [0, 1, 2])
    sim.reset(mask=torch.zeros(3, dtype=torch.bool, device=device))
    assert_same_state(state_of(sim, [0, 1, 2]), before)
    assert sim.env_episode.tolist() == [1, 1, 1]


def test_steps_after_a_masked_reset_match_between_batches(device, backend):
    # After a masked reset the dynamics still draw from the batch's (episode, t) streams keyed by
    # the global environment index, so two batches that share the history of environment 1 agree
    # on it step after step.
    big = CMOMMT(n_envs=4, device=device, **WORLD)
    small = CMOMMT(n_envs=2, device=device, **WORLD)
    for sim in (big, small):
        sim.reset()
    for step in range(20):
        actions = random_actions(4, 3, step, device)
        big.step(actions)
        small.step(actions[:2])
        if step == 7:
            big.reset(mask=torch.tensor([False, True, True, False], device=device))
            small.reset(mask=torch.tensor([False, True], device=device))
        assert_same_state(state_of(big, [0, 1]), state_of(small, [0, 1]))
    assert big.env_episode.tolist() == [0, 1, 1, 0] and small.env_episode.tolist() == [0, 1]


@pytest.mark.parametrize(
    "mask, message",
    [
        (torch.ones(3, dtype=torch.int64), "bool"),
        (torch.ones(2, dtype=torch.bool), "shape"),
        (torch.ones(3, 2, dtype=torch.bool), "shape"),
    ],
    ids=["int", "short", "wide"],
)
def test_bad_masks_are_refused(mask, message):
    sim = CMOMMT(n_envs=3, **WORLD)
    sim.reset()
    with pytest.raises(ValueError, match=message):
        sim.reset(mask=mask)


def test_seed_and_mask_together_are_refused():
    sim = CMOMMT(n_envs=2, **WORLD)
    with pytest.raises(ValueError, match="seed"):
        sim.reset(seed=1, mask=torch.tensor([True, False]))


def test_a_random_policy_draws_afresh_in_the_environments_a_masked_reset_restarts(device, backend):
    # p_change = 0 holds every robot's first action for the whole episode; the environments a
    # masked reset restarts take the step's fresh draws (as every robot does at t = 0), the
    # others keep theirs.
    from lazyq_torch.policies import RandomPolicy

    sim = CMOMMT(n_envs=3, device=device, **WORLD)
    policy = RandomPolicy(p_change=0.0)
    policy.reset()
    situations = sim.reset()
    first = policy.act(situations, sim).clone()
    for _ in range(3):
        situations = sim.step(first).situations
        assert torch.equal(policy.act(situations, sim), first)
    situations = sim.reset(mask=torch.tensor([False, True, False], device=device))
    fresh = sim.agent_uniform(policy.stream, 3)
    actions = policy.act(situations, sim)
    assert torch.equal(actions[[0, 2]], first[[0, 2]])
    assert torch.equal(actions[1, :, 0], 2.0 * fresh[1, :, 0] - 1.0) and torch.equal(actions[1, :, 1], fresh[1, :, 1])
    assert not torch.equal(actions[1], first[1])
    held = actions.clone()
    situations = sim.step(held).situations
    assert torch.equal(policy.act(situations, sim), held)  # held again until the next reset


@pytest.mark.parametrize("name", ["center_of_gravity", "acmommt"])
def test_baselines_wander_afresh_after_a_masked_reset_on_every_path(device, name):
    # The compiled baselines take their wander step in the kernel, except at the first step
    # after a masked reset (the torch RandomPolicy draws for the restarted environments): the
    # actions equal the torch reference's through the reset.
    from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy

    make = {"center_of_gravity": CenterOfGravityPolicy, "acmommt": ACMOMMTPolicy}[name]
    world = dict(WORLD, n_robots=4, arena_radius=9.0)  # a wide arena: robots that sense nothing wander
    sims = [CMOMMT(n_envs=4, device=device, **world) for _ in range(2)]
    policies = [make(wander_p_change=0.0), make(wander_p_change=0.0)]
    situations = [sim.reset() for sim in sims]
    restarted = torch.tensor([True, False, True, False], device=device)
    for step in range(12):
        if step == 5:
            situations = [sim.reset(mask=restarted) for sim in sims]
            before = policies[0].wander._held.clone()
        fast = policies[0].act(situations[0], sims[0])
        reference = policies[1].act_torch(situations[1], sims[1])
        assert torch.equal(fast, reference), step
        if step == 5:  # some robot of a restarted environment wanders, with a new action
            wanders = (fast == policies[0].wander._held).all(-1) & (fast != before).any(-1)
            assert bool(wanders[restarted].any())
        situations = [sim.step(fast).situations for sim in sims]
