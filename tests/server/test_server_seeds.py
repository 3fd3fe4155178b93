"""Episode seeds and slots over the wire (protocol 2): reset(seeds) and predict(obs, instructions, slots)."""

from __future__ import annotations

import numpy as np
import pytest
from served_tiny import NoisyPolicy, make_obs

from tvaudit.errors import TvauditError
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.server import PolicyServer

INSTR = ["open the drawer", "push the puck", "close it", "reach"]
SEEDS = [11, 2**63 - 1, 0, 5]  # the largest seed the protocol takes, too


def solo(seed: int, obs: dict, instruction: str, calls: int) -> list[np.ndarray]:
    """Independent reference: the episode alone in its batch, in process, `calls` queries in a row."""
    policy = NoisyPolicy(seed=3)
    policy.reset([seed])
    return [policy.predict(obs, [instruction])[0] for _ in range(calls)]


def test_a_rows_actions_depend_only_on_its_seed_and_obs_not_on_its_batch():
    obs = make_obs(4, seed=1)
    rows = [{k: v[i:i + 1] for k, v in obs.items()} for i in range(4)]
    want = [solo(SEEDS[i], rows[i], INSTR[i], calls=2) for i in range(4)]
    with PolicyServer(NoisyPolicy(seed=3)) as server:
        remote = RemotePolicy(server.url, timeout=5)
        assert remote.stochastic is True
        remote.reset(SEEDS)
        # each episode's first query: slots 2 and 0 together, then 3 and 1; its second: all four, reordered
        for call, order in ((0, [2, 0]), (0, [3, 1]), (1, [1, 3, 0, 2])):
            got = remote.predict({k: v[order] for k, v in obs.items()}, [INSTR[i] for i in order], slots=order)
            for row, slot in enumerate(order):
                assert got[row].tobytes() == want[slot][call].tobytes()
        # the same batch in process (the server adds nothing): bitwise the served answer
        local = NoisyPolicy(seed=3)
        local.reset(SEEDS)
        remote.reset(SEEDS)
        assert remote.predict(obs, INSTR).tobytes() == local.predict(obs, INSTR).tobytes()


def test_two_seeds_give_different_actions_and_the_same_seed_the_same():
    obs = make_obs(2, seed=4)
    same = {k: np.concatenate([v[:1], v[:1]]) for k, v in obs.items()}
    with PolicyServer(NoisyPolicy(seed=3)) as server:
        remote = RemotePolicy(server.url, timeout=5)
        remote.reset([7, 8])
        a = remote.predict(same, INSTR[:2])
        remote.reset([7, 7])
        b = remote.predict(same, INSTR[:1] * 2)
    assert not np.array_equal(a[0], a[1])  # same obs, same instruction, different seed
    assert b[0].tobytes() == b[1].tobytes() == a[0].tobytes()


def test_seeds_and_slots_reach_a_deterministic_policy_unchanged(server, policy):
    remote = RemotePolicy(server.url, timeout=5)
    remote.reset(np.array([4, 9, 1]))  # numpy ints are sent as ints
    remote.predict(make_obs(2), INSTR[:2], slots=[2, 0])
    remote.predict(make_obs(3), INSTR[:3])
    assert policy.resets == [[4, 9, 1]] and policy.slots == [[2, 0], None]


@pytest.mark.parametrize(
    "seeds, message",
    [
        ([1, -1], r"seeds\[1\] is -1; every seed must be an int in \[0, 2\*\*63\)"),
        ([2**63], r"seeds\[0\] is 9223372036854775808"),
        ([1.5], r"seeds\[0\] is 1.5"),
        ([True], r"seeds\[0\] is True"),
        ("123", r"seeds must be a list of ints \(one per episode slot\) or null, got str"),
    ],
)
def test_bad_seeds_are_refused_naming_the_field(server, policy, seeds, message):
    remote = RemotePolicy(server.url, timeout=5)
    with pytest.raises(TvauditError, match=message):
        remote._call("/reset", {"seeds": seeds})
    assert policy.resets == []  # the policy never saw them


@pytest.mark.parametrize(
    "slots, rows, message",
    [
        ([0, 3], 2, r"slots\[1\] is 3; a slot is an int in \[0, 3\)"),
        ([0], 2, "slots has 1 entries for 2 batch rows"),
        ([1, 1], 2, "slots repeat an episode slot"),
        ([0, -1], 2, r"slots\[1\] is -1"),
        (None, 4, r"4 rows stand for slots 0..3, but only 3 episode slots are open"),
        ({"0": 1}, 1, "slots must be a list of ints"),
    ],
)
def test_bad_slots_are_refused_naming_the_field(server, policy, slots, rows, message):
    remote = RemotePolicy(server.url, timeout=5)
    remote.reset([5, 6, 7])
    with pytest.raises(TvauditError, match=message):
        remote._call("/infer", {"obs": make_obs(rows), "instructions": INSTR[:rows], "edit_id": None, "slots": slots})
    assert policy.slots == []


def test_without_seeds_slots_are_bounded_by_the_batch_cap():
    policy = NoisyPolicy(seed=3)
    with PolicyServer(policy, max_batch=4) as server:
        remote = RemotePolicy(server.url, timeout=5)
        remote.reset()
        remote.predict(make_obs(1), INSTR[:1], slots=[3])  # without seeds, slot s stands for seed s
        with pytest.raises(TvauditError, match=r"slots\[0\] is 4; a slot is an int in \[0, 4\)"):
            remote.predict(make_obs(1), INSTR[:1], slots=[4])
    assert policy.slots == [[3]]  # the refused one never reached the policy
