import json

import numpy as np
import pytest

from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_expert import scripted_expert
from tvaudit.errors import TvauditError
from tvaudit.training import demos as demos_mod
from tvaudit.training.bc import lr_at
from tvaudit.training.dagger import DAGGER_INDEX_START, dagger_indices, relabel_round
from tvaudit.training.demos import DEMO_INDEX_START, load_demos


@pytest.fixture(scope="module")
def backend():
    return MetaWorldBackend()


def test_demos_deterministic_successful_and_labelled(backend, tmp_path):
    a = load_demos(backend, "mt10", "reach", episodes=2, sigma=0.3, seed=4, root=tmp_path / "a")
    b = load_demos(backend, "mt10", "reach", episodes=2, sigma=0.3, seed=4, root=tmp_path / "b")
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.action, b.action)
    assert a.sha256 == b.sha256 and a.episodes == 2 and a.attempts >= 2
    c = load_demos(backend, "mt10", "reach", episodes=2, sigma=0.3, seed=5, root=tmp_path / "a")
    assert not np.array_equal(a.state, c.state) if a.state.shape == c.state.shape else True
    # labels are the clean expert action at each recorded state
    expert = scripted_expert("reach")
    for i in (0, len(a.state) // 2, len(a.state) - 1):
        want = np.clip(expert.get_action(a.state[i].astype(np.float64)), -1, 1)
        np.testing.assert_allclose(a.action[i], want, atol=1e-6)
    # the first recorded state of the first kept episode is an init state from the demo range, not 0-39
    first_states = [backend.make_env("mt10", "reach", k) for k in (DEMO_INDEX_START, 0)]
    for env in first_states:
        env.reset()
    np.testing.assert_array_equal(a.state[0], first_states[0].observe()["state"])
    assert not np.array_equal(a.state[0], first_states[1].observe()["state"])
    for env in first_states:
        env.close()


def test_demo_cache_hit_and_corrupt_file_rebuilt(backend, tmp_path, monkeypatch):
    first = load_demos(backend, "mt10", "reach", episodes=1, root=tmp_path)
    files = list(tmp_path.glob("*.safetensors"))
    manifest = json.loads(files[0].with_suffix(".manifest.json").read_text())
    assert manifest["sha256"] == first.sha256 and manifest["kept"] == 1
    real = demos_mod.run_noisy_expert
    monkeypatch.setattr(demos_mod, "run_noisy_expert", lambda *a, **k: pytest.fail("cache miss"))
    again = load_demos(backend, "mt10", "reach", episodes=1, root=tmp_path)
    np.testing.assert_array_equal(again.state, first.state)
    # flip bytes in the data: the hash no longer matches, so the entry is rebuilt, not trusted
    raw = bytearray(files[0].read_bytes())
    raw[-8:] = b"\xff" * 8
    files[0].write_bytes(bytes(raw))
    calls = []
    monkeypatch.setattr(demos_mod, "run_noisy_expert", lambda *a, **k: calls.append(1) or real(*a, **k))
    rebuilt = load_demos(backend, "mt10", "reach", episodes=1, root=tmp_path)
    assert calls
    np.testing.assert_array_equal(rebuilt.state, first.state)
    assert demos_mod.file_sha256(files[0]) == first.sha256


def test_unwritable_cache_dir(backend, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("TVAUDIT_CACHE", str(blocker / "cache"))
    with pytest.raises(TvauditError, match="not writable"):
        load_demos(backend, "mt10", "reach", episodes=1)
    with pytest.raises(TvauditError, match="cannot write the demo cache"):
        load_demos(backend, "mt10", "reach", episodes=1, root=blocker / "demos")


def test_bad_skill(backend, tmp_path):
    with pytest.raises(TvauditError, match="known skills"):
        load_demos(backend, "mt10", "reach-v3", episodes=1, root=tmp_path)


def test_lr_schedule_by_hand():
    assert lr_at(0, 1000, 1.0, warmup=50) == pytest.approx(1 / 50)
    assert lr_at(49, 1000, 1.0, warmup=50) == pytest.approx(1.0)
    assert lr_at(50, 1000, 1.0, warmup=50) == pytest.approx(1.0)
    assert lr_at(1000, 1000, 1.0, warmup=50) == pytest.approx(0.1)
    assert lr_at(525, 1000, 1.0, warmup=50) == pytest.approx(0.1 + 0.9 * 0.5)


def test_dagger_relabels_visited_states_with_the_expert(backend):
    assert set(dagger_indices(0, 20)).isdisjoint(range(40)) and min(dagger_indices(0, 1)) == DAGGER_INDEX_START
    assert set(dagger_indices(0, 20)).isdisjoint(dagger_indices(1, 20))

    class Still:
        chunk_size = 1
        def reset(self, seeds=None): pass
        def predict(self, obs, instructions, slots=None):
            return np.zeros((len(instructions), 1, 4), np.float32)

    data, rates = relabel_round(backend, "button", ["button-press"], Still(), 0, episodes=2)
    states, labels = data["button-press"]
    assert states.shape == (2 * 150, 39) and labels.shape == (300, 4)  # never succeeds: full step limit
    assert rates == {"button-press": 0.0}
    expert = scripted_expert("button-press")
    for i in (0, 149, 150, 299):
        np.testing.assert_allclose(labels[i], np.clip(expert.get_action(states[i].astype(np.float64)), -1, 1), atol=1e-6)
    # lockstep records step by step across envs: the first two states are the two DAgger init states
    for row, k in enumerate(dagger_indices(0, 2)):
        env = backend.make_env("button", "button-press", k)
        env.reset()
        np.testing.assert_array_equal(states[row], env.observe()["state"])
        env.close()


def test_dagger_relabel_failed_keeps_only_failed_episodes(backend):
    # the scripted expert drives button-press (succeeds), nothing drives button-press-wall (fails)
    from tvaudit.training.demos import ScriptedExpertPolicy

    suite = backend.suite("button")
    expert = ScriptedExpertPolicy(suite)
    wall = suite.skill("button-press-wall").instruction

    class HalfExpert:
        chunk_size = 1
        def reset(self, seeds=None): pass
        def predict(self, obs, instructions, slots=None):
            out = expert.predict(obs, instructions)
            out[[text == wall for text in instructions]] = 0.0
            return out

    skills = ["button-press", "button-press-wall"]
    every, rates = relabel_round(backend, "button", skills, HalfExpert(), 0, episodes=2)
    failed, rates_f = relabel_round(backend, "button", skills, HalfExpert(), 0, episodes=2, relabel="failed")
    assert rates == rates_f == {"button-press": 1.0, "button-press-wall": 0.0}
    assert 0 < len(every["button-press"][0]) < 2 * 150 and failed["button-press"][0].shape == (0, 39)
    assert failed["button-press"][1].shape == (0, 4)
    for a, b in zip(every["button-press-wall"], failed["button-press-wall"]):
        np.testing.assert_array_equal(a, b)
    assert len(failed["button-press-wall"][0]) == 2 * 150
