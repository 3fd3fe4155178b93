from __future__ import annotations

import http.client
import pickle
import time

import msgpack
import numpy as np
import pytest
import torch
from served_tiny import ShiftEdit, TinyPolicy, make_obs

import tvaudit.policies.server as server_mod
from tvaudit.errors import TvauditError
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.protocol import decode, encode
from tvaudit.policies.server import PolicyServer

INSTR = ["open the drawer", "push the puck", "close it"]


def test_encode_decode_keeps_dtype_shape_and_bytes():
    arrays = [np.arange(12, dtype=">i4").reshape(3, 4), np.zeros((0, 2), np.float16), np.array(2.5), np.ones((2, 3), bool)]
    back = decode(encode({"a": arrays, "s": "x", "n": None}))
    for a, b in zip(arrays, back["a"], strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        b[...] = 0  # decoded arrays are writable copies
    assert back["s"] == "x" and back["n"] is None


def test_health_reports_policy_metadata(server):
    remote = RemotePolicy(server.url, timeout=5)
    info = remote.health()
    assert info["policy"] == "TinyPolicy"
    assert (remote.chunk_size, remote.action_dim) == (2, 3)
    assert remote.obs_spec["image"].shape == (4, 4, 3) and remote.obs_spec["image"].dtype == "uint8"
    assert remote.obs_spec["state"].shape == (5,) and remote.obs_spec["state"].dtype == "float32"
    assert info["edit"] is None and info["editable"] and info["metadata"] == {"checkpoint": "tiny"}
    assert remote.stochastic is False and remote.max_batch == 256
    # 2 x 256 rows of (48 uint8 + 5 float32) bytes + 1 MiB: twice a full batch of the declared inputs
    assert remote.max_body == 2 * 256 * (48 + 20) + 2**20


def test_infer_round_trip_is_bitwise_equal_to_local_predict(server, policy):
    local = TinyPolicy(seed=3)
    remote = RemotePolicy(server.url, timeout=5)
    for seed in range(3):
        obs = make_obs(3, seed)
        got = remote.predict(obs, INSTR)
        want = local.predict(obs, INSTR)
        assert got.dtype == want.dtype and got.shape == (3, 2, 3)
        assert got.tobytes() == want.tobytes()
    remote.reset()
    assert policy.resets == [None] and policy.slots == [None] * 3  # the calls without seeds or slots still work


def test_float64_state_is_cast_and_float_image_refused(server):
    remote = RemotePolicy(server.url, timeout=5)
    obs = make_obs(3)
    want = TinyPolicy(seed=3).predict(obs, INSTR)
    obs64 = dict(obs, state=obs["state"].astype(np.float64))
    assert remote.predict(obs64, INSTR).tobytes() == want.tobytes()
    with pytest.raises(TvauditError, match="'image' has dtype float32, the policy expects uint8"):
        remote.predict(dict(obs, image=obs["image"].astype(np.float32)), INSTR)


def test_apply_edit_changes_outputs_and_clear_edit_restores_them_bitwise(server, policy):
    remote = RemotePolicy(server.url, timeout=5)
    obs = make_obs(3, 7)
    before = remote.predict(obs, INSTR)
    saved = {k: v.detach().clone() for k, v in policy.weights().items()}
    handle = remote.apply_edit({"key": "bias", "delta": 0.5})
    edited = remote.predict(obs, INSTR)
    # independent computation: the bias shift moves every action by exactly delta (up to float rounding)
    np.testing.assert_allclose(edited - before, 0.5, rtol=0, atol=1e-5)
    assert remote.health()["edit"]["spec"] == {"key": "bias", "delta": 0.5}
    with pytest.raises(TvauditError, match="already applied"):
        remote.apply_edit({"key": "weight", "delta": 1.0})
    handle.revert()
    assert remote.predict(obs, INSTR).tobytes() == before.tobytes()
    for k, v in policy.weights().items():
        assert torch.equal(v, saved[k])
    assert remote.clear_edit() is False  # nothing left to revert


def test_a_client_never_gets_actions_from_an_edit_it_did_not_apply(server):
    a = RemotePolicy(server.url, timeout=5)
    b = RemotePolicy(server.url, timeout=5)
    a.apply_edit({"key": "bias", "delta": 1.0})
    with pytest.raises(TvauditError, match="edit mismatch"):
        b.predict(make_obs(3), INSTR)
    late = RemotePolicy(server.url, timeout=5)  # connects after the edit: adopts it
    assert late.edit_id == a.edit_id
    late.predict(make_obs(3), INSTR)


@pytest.mark.parametrize(
    "obs, instructions, message",
    [
        ({"image": make_obs(3)["image"]}, INSTR, r"missing \['state'\], unexpected \[\]"),
        ({**make_obs(3), "depth": np.zeros((3, 2))}, INSTR, r"missing \[\], unexpected \['depth'\]"),
        ({**make_obs(3), "state": np.zeros((3, 6), np.float32)}, INSTR, r"'state' has shape \(6,\) per row, the policy expects \(5,\)"),
        (make_obs(2), INSTR, "batch size mismatch: 3 instructions"),
    ],
)
def test_bad_observations_get_a_clear_error(server, obs, instructions, message):
    remote = RemotePolicy(server.url, timeout=5)
    with pytest.raises(TvauditError, match=message):
        remote.predict(obs, instructions)


def test_protocol_mismatch_is_a_clear_error(server, monkeypatch):
    conn = http.client.HTTPConnection("127.0.0.1", int(server.url.rsplit(":", 1)[1]), timeout=5)
    conn.request("POST", "/reset", body=msgpack.packb({"protocol": 999}))
    resp = conn.getresponse()
    message = decode(resp.read())
    assert resp.status == 400 and "the client speaks tvaudit policy protocol 999" in message["error"]
    monkeypatch.setattr(server_mod, "PROTOCOL_VERSION", 3)  # the server now answers as a newer version
    with pytest.raises(TvauditError, match="the server at http://127.0.0.1:[0-9]+ speaks tvaudit policy protocol 3"):
        RemotePolicy(server.url, timeout=5)


def test_unknown_endpoint_and_policy_bug_are_reported():
    class Broken(TinyPolicy):
        def predict(self, obs, instructions, slots=None):
            raise RuntimeError("cuda out of memory")

    with PolicyServer(Broken(), port=0) as s:
        remote = RemotePolicy(s.url, timeout=5)
        with pytest.raises(TvauditError, match="RuntimeError: cuda out of memory"):
            remote.predict(make_obs(3), INSTR)
        with pytest.raises(TvauditError, match="no endpoint POST /nope"):
            remote._call("/nope", {})
        with pytest.raises(TvauditError, match="apply_edit: invalid edit spec: .*'not-an-op'"):
            remote.apply_edit({"op": "not-an-op"})
        assert remote.health()["policy"] == "Broken"  # the server kept serving


def test_timeout_is_a_clear_error_and_the_client_recovers():
    with PolicyServer(TinyPolicy(delay_s=0.6), port=0, editor=ShiftEdit) as s:
        remote = RemotePolicy(s.url, timeout=0.2)
        with pytest.raises(TvauditError, match=r"did not answer POST /infer within 0.2 s"):
            remote.predict(make_obs(3), INSTR)
        remote.timeout = 5
        assert remote.predict(make_obs(3), INSTR).shape == (3, 2, 3)


def test_unreachable_server_and_pickled_client():
    with PolicyServer(TinyPolicy(seed=3), port=0) as s:
        remote = RemotePolicy(s.url, timeout=5)
        remote.predict(make_obs(3), INSTR)
        clone = pickle.loads(pickle.dumps(remote))  # e.g. shipped to a Ray worker
        assert clone.predict(make_obs(3), INSTR).tobytes() == remote.predict(make_obs(3), INSTR).tobytes()
        url = s.url
    with pytest.raises(TvauditError, match="cannot reach policy server"):
        RemotePolicy(url, timeout=2)


def test_the_edit_applier_serves_local_and_remote_policies_alike(server):
    from tvaudit.policies.client import apply_edit

    remote = RemotePolicy(server.url, timeout=5)
    obs = make_obs(3)
    before = remote.predict(obs, INSTR)
    handle = apply_edit(remote.weights(), {"key": "bias", "delta": -0.25})
    assert not np.array_equal(remote.predict(obs, INSTR), before)
    handle.revert()
    assert remote.predict(obs, INSTR).tobytes() == before.tobytes()
    with pytest.raises(TvauditError, match="live on the server"):
        remote.weights()["bias"]


def test_weights_layer_negation_over_the_server_is_exact(tmp_path):
    """The default editor: tvaudit.vectors.apply_inplace of a negate spec, paths as seen by the server."""
    from safetensors.torch import save_file

    served = TinyPolicy(seed=3)
    g = torch.Generator().manual_seed(11)
    tau = {k: 0.1 * torch.randn(v.shape, generator=g) for k, v in served.weights().items()}
    save_file(tau, str(tmp_path / "tau.safetensors"))
    expected = TinyPolicy(seed=3)  # independent: theta_goal - 0.5 tau by hand
    with torch.no_grad():
        for k, v in expected.weights().items():
            v.sub_(0.5 * tau[k])
    obs = make_obs(3, 2)
    with PolicyServer(served) as s:
        remote = RemotePolicy(s.url, timeout=10)
        before = remote.predict(obs, INSTR)
        remote.apply_edit({"op": "negate", "vectors": [str(tmp_path / "tau.safetensors")], "alpha": 0.5})
        np.testing.assert_allclose(remote.predict(obs, INSTR), expected.predict(obs, INSTR), rtol=0, atol=1e-5)
        assert remote.clear_edit() is True
        assert remote.predict(obs, INSTR).tobytes() == before.tobytes()


def test_one_worker_per_server_claims_and_leases():
    from tvaudit.policies.client import claim_server

    with PolicyServer(TinyPolicy(), lease_s=0.3) as s1, PolicyServer(TinyPolicy(), lease_s=60) as s2:
        a = RemotePolicy(s1.url, timeout=5, claim=True)
        with pytest.raises(TvauditError, match="claimed by another client"):
            RemotePolicy(s1.url, timeout=5, claim=True)
        b = claim_server([s1.url, s2.url], timeout=5)  # s1 is held by a: b takes s2
        assert b.url == s2.url
        with pytest.raises(TvauditError, match=r"no policy server could be claimed \(2 tried\)"):
            claim_server([s1.url, s2.url], timeout=5)
        a.predict(make_obs(3), INSTR)  # a's requests renew its claim; once idle past the lease it lapses
        time.sleep(0.4)
        c = RemotePolicy(s1.url, timeout=5, claim=True)
        c.close()  # releasing frees the server at once
        RemotePolicy(s2.url, timeout=5).close()  # closing an unclaimed client releases nothing
        assert claim_server([s1.url, s2.url], timeout=5).url == s1.url
