"""The policy server on a shared cluster: non-finite actions, token, enforced claim, allowed dirs, body and
batch caps, no tracebacks in replies. Every server here listens on loopback."""

from __future__ import annotations

import http.client
import json
import logging
import time

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from served_tiny import ShiftEdit, TinyPolicy, make_obs

from tvaudit.errors import TvauditError
from tvaudit.policies.client import RemotePolicy, claim_server
from tvaudit.policies.protocol import PROTOCOL_VERSION, TOKEN_ENV, decode, encode
from tvaudit.policies.server import PolicyServer

INSTR = ["open the drawer", "push the puck", "close it"]
TOKEN = "s3cret-token"


def raw(server: PolicyServer, method: str, path: str, headers: dict[str, str], body: bytes = b"") -> tuple[int, dict]:
    """One request with exactly these headers (no Content-Length unless given); -> (status, decoded reply)."""
    host, port = server._httpd.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=20)
    try:
        conn.putrequest(method, path, skip_accept_encoding=True)
        for k, v in headers.items():
            conn.putheader(k, v)
        conn.endheaders(body or None)
        resp = conn.getresponse()
        return resp.status, decode(resp.read())
    finally:
        conn.close()


def message(**payload) -> bytes:
    return encode({"protocol": PROTOCOL_VERSION, "owner": None, **payload})


class NaNPolicy(TinyPolicy):
    def predict(self, obs, instructions, slots=None):
        out = super().predict(obs, instructions, slots)
        out[1, 0, 2], out[2, 1, 0] = np.nan, np.inf
        return out


def test_non_finite_actions_are_an_error_naming_the_rows_never_actions():
    with PolicyServer(NaNPolicy(seed=3)) as s:
        with pytest.raises(TvauditError, match=r"non-finite actions \(NaN or inf\) in batch rows \[1, 2\] of 3"):
            RemotePolicy(s.url, timeout=5).predict(make_obs(3), INSTR)
        body = message(obs=make_obs(3), instructions=INSTR, edit_id=None)
        status, reply = raw(s, "POST", "/infer", {"Content-Length": str(len(body))}, body)
    assert status == 500 and reply["ok"] is False and "result" not in reply


def test_a_policy_bug_reaches_the_client_as_one_line_and_the_log_as_a_traceback(caplog):
    class Broken(TinyPolicy):
        def predict(self, obs, instructions, slots=None):
            raise RuntimeError("cuda out of memory")

    body = message(obs=make_obs(3), instructions=INSTR, edit_id=None)
    with PolicyServer(Broken()) as s, caplog.at_level(logging.ERROR, "tvaudit.policies.server"):
        status, reply = raw(s, "POST", "/infer", {"Content-Length": str(len(body))}, body)
    assert status == 500 and set(reply) == {"protocol", "ok", "error"}
    assert reply["error"] == "RuntimeError: cuda out of memory (traceback in the server's log)"
    assert any("Traceback" in r for r in caplog.text.splitlines()) and "cuda out of memory" in caplog.text


def test_a_host_other_than_loopback_needs_a_token():
    with pytest.raises(TvauditError, match=f"a policy server on 0.0.0.0 needs a shared token \\(--token or {TOKEN_ENV}\\)"):
        PolicyServer(TinyPolicy(), host="0.0.0.0")
    with pytest.raises(TvauditError, match="a policy server on 0.0.0.0 needs allow_dirs"):
        PolicyServer(TinyPolicy(), host="0.0.0.0", token=TOKEN)  # refused before it binds: nothing listens


def test_token_is_required_and_health_without_it_reveals_nothing(monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with PolicyServer(TinyPolicy(seed=3), token=TOKEN, metadata={"checkpoint": "/data/ckpt/goal"}) as s:
        with pytest.raises(TvauditError, match=f"requires its shared token \\(none was sent\\).*set {TOKEN_ENV}"):
            RemotePolicy(s.url, timeout=5)
        with pytest.raises(TvauditError, match="the token sent was refused"):
            RemotePolicy(s.url, timeout=5, token=TOKEN + "x")
        status, reply = raw(s, "GET", "/health", {})
        assert status == 200 and reply["result"] == {"authorized": False, "token_required": True}
        body = message(seeds=None)
        for auth in ({}, {"Authorization": f"Bearer {TOKEN[:-1]}"}, {"Authorization": TOKEN}):
            status, reply = raw(s, "POST", "/reset", {"Content-Length": str(len(body)), **auth}, body)
            assert status == 401 and "missing or wrong token" in reply["error"]
        assert s.resident.policy.resets == []  # none of them reached the policy
        good = RemotePolicy(s.url, timeout=5, token=TOKEN)
        assert good.health()["metadata"] == {"checkpoint": "/data/ckpt/goal"}
        good.reset([1, 2, 3])
        monkeypatch.setenv(TOKEN_ENV, TOKEN)  # the client reads the variable when no token is given
        from_env = RemotePolicy(s.url, timeout=5)
        np.testing.assert_array_equal(from_env.predict(make_obs(3), INSTR), TinyPolicy(seed=3).predict(make_obs(3), INSTR))
        monkeypatch.delenv(TOKEN_ENV)
        assert claim_server([s.url], timeout=5, token=TOKEN).owner is not None  # served_runtime's path
        assert s.resident.policy.resets == [[1, 2, 3]]


def test_the_claim_is_enforced_on_every_state_changing_request():
    with PolicyServer(TinyPolicy(seed=3), editor=ShiftEdit, lease_s=0.5) as s:
        holder = RemotePolicy(s.url, timeout=5, claim=True)
        other = RemotePolicy(s.url, timeout=5)
        refused = "claimed by another client"
        with pytest.raises(TvauditError, match=refused):
            other.apply_edit({"key": "bias", "delta": 1.0})
        holder.apply_edit({"key": "bias", "delta": 1.0})
        other.edit_id = holder.edit_id  # even knowing the edit id
        for call in (lambda: other.predict(make_obs(3), INSTR), lambda: other.reset([0]), other.clear_edit):
            with pytest.raises(TvauditError, match=refused):
                call()
        status, _ = raw(s, "POST", "/clear_edit", {"Content-Length": str(len(message()))}, message())
        assert status == 409
        assert s.resident.health()["edit"] is not None
        assert s.resident.policy.resets == [] and len(s.resident.policy.slots) == 0
        holder.predict(make_obs(3), INSTR)
        assert holder.clear_edit() is True
        time.sleep(0.6)  # the holder went idle past its lease: the claim lapsed
        other.reset([0])
        holder.reset([1])  # the holder's claim renews: others are refused again
        with pytest.raises(TvauditError, match=refused):
            other.reset([2])
        holder.close()
        other.reset([3])
        assert s.resident.policy.resets == [[0], [1], [3]]


@pytest.fixture
def dirs(tmp_path):
    """allowed/ with a task vector of TinyPolicy's shape; outside/ with another; a link from allowed/ to it."""
    allowed, outside = tmp_path / "allowed", tmp_path / "outside"
    allowed.mkdir(), outside.mkdir()
    tau = {k: torch.full(v.shape, 0.25) for k, v in TinyPolicy().weights().items()}
    for d in (allowed, outside):
        save_file(tau, str(d / "tau.safetensors"))
    (outside / "secret.txt").write_text("x")
    (allowed / "link.safetensors").symlink_to(outside / "tau.safetensors")
    (allowed / "linkdir").symlink_to(outside)
    # a checkpoint dir inside whose model file links out, and a sharded one whose weight map points out
    (allowed / "ckpt").mkdir()
    (allowed / "ckpt" / "model.safetensors").symlink_to(outside / "tau.safetensors")
    (allowed / "sharded").mkdir()
    (allowed / "sharded" / "model.safetensors.index.json").write_text(json.dumps(
        {"metadata": {}, "weight_map": {k: "../../outside/tau.safetensors" for k in tau}}))
    return allowed, outside


def test_edits_read_only_under_the_allowed_dirs(dirs):
    allowed, outside = dirs
    with PolicyServer(TinyPolicy(seed=3), allow_dirs=[allowed]) as s:
        remote = RemotePolicy(s.url, timeout=5)
        remote.apply_edit({"op": "negate", "vectors": [str(allowed / "tau.safetensors")], "alpha": 1.0})
        assert remote.clear_edit() is True
        rule = "is refused: a served edit may only read files under the server's --allow-dir directories"
        refused = {
            "outside file": {"op": "negate", "vectors": [str(outside / "tau.safetensors")]},
            "missing outside": {"op": "negate", "vectors": [str(outside / "nope.safetensors")]},
            "outside dir": {"op": "negate", "vectors": [str(outside)]},
            "link out": {"op": "negate", "vectors": [str(allowed / "link.safetensors")]},
            "dir link out": {"op": "negate", "vectors": [str(allowed / "linkdir" / "tau.safetensors")]},
            "dot-dot": {"op": "negate", "vectors": [str(allowed / ".." / "outside" / "tau.safetensors")]},
            "dir with a file linked out": {"op": "negate", "vectors": [str(allowed / "ckpt")]},
            "shards out": {"op": "negate", "vectors": [str(allowed / "sharded")]},
            "an index named itself": {"op": "negate",
                                      "vectors": [str(allowed / "sharded" / "model.safetensors.index.json")]},
            "goal": {"op": "negate", "goal": str(outside), "vectors": [str(allowed / "tau.safetensors")]},
            "base": {"op": "compose", "anchor": "base", "base": str(outside),
                     "vectors": [str(allowed / "tau.safetensors")]},
            "retain": {"op": "project", "mode": "retain_orthogonal", "vectors": [str(allowed / "tau.safetensors")],
                       "retain": [str(outside / "tau.safetensors")]},
        }
        errors = {}
        for case, spec in refused.items():
            with pytest.raises(TvauditError) as e:
                remote.apply_edit(spec)
            errors[case] = str(e.value)
            assert rule in errors[case] and "secret" not in errors[case], case
        assert s.resident.health()["edit"] is None
    # an existing and a missing file outside get the same words: the reply tells nothing about existence
    assert errors["outside file"].replace("tau.safetensors", "F") == errors["missing outside"].replace("nope.safetensors", "F")


def test_body_caps_and_malformed_headers_get_a_clear_reply_without_a_traceback(caplog):
    with PolicyServer(TinyPolicy(seed=3), read_timeout=0.5, request_timeout=30) as s, \
            caplog.at_level(logging.WARNING, "tvaudit.policies.server"):
        status, reply = raw(s, "POST", "/infer", {"Content-Length": "1000000000000"})
        assert status == 413 and f"exceeds this server's limit of {s.resident.max_body} bytes" in reply["error"]
        status, reply = raw(s, "POST", "/infer", {"Content-Length": "abc"})
        assert status == 400 and reply["error"] == "Content-Length 'abc' is not a byte count"
        status, reply = raw(s, "POST", "/infer", {})
        assert status == 400 and "needs one Content-Length header" in reply["error"]
        status, reply = raw(s, "POST", "/infer", {"Content-Length": "5", "Transfer-Encoding": "chunked"})
        assert status == 400 and "chunked request bodies are not supported" in reply["error"]
        t0 = time.monotonic()
        status, reply = raw(s, "POST", "/infer", {"Content-Length": "100"}, b"x" * 10)  # then the client stalls
        assert time.monotonic() - t0 < 5  # answered after read_timeout, not after request_timeout (30 s)
        assert status == 400 and "ended after 10 of the 100 bytes" in reply["error"]
        assert RemotePolicy(s.url, timeout=5).predict(make_obs(3), INSTR).shape == (3, 2, 3)  # still serving
    assert "Traceback" not in caplog.text


def test_batches_above_the_cap_are_refused_before_the_policy_sees_them():
    with PolicyServer(TinyPolicy(seed=3), max_batch=2) as s:
        remote = RemotePolicy(s.url, timeout=5)
        with pytest.raises(TvauditError, match=r"a batch of 3 rows exceeds this server's limit of 2 \(tvaudit serve --max-batch\)"):
            remote.predict(make_obs(3), INSTR)
        assert s.resident.policy.slots == []
        remote.predict(make_obs(2), INSTR[:2])
    with PolicyServer(TinyPolicy(seed=3), max_body=4096) as s:  # the client refuses to upload what will be refused
        remote = RemotePolicy(s.url, timeout=5)
        big = {"image": np.zeros((100, 4, 4, 3), np.uint8), "state": np.zeros((100, 5), np.float32)}
        with pytest.raises(TvauditError, match=r"a /infer request of \d+ bytes exceeds the limit of 4096 bytes"):
            remote.predict(big, ["x"] * 100)



@pytest.mark.parametrize("array", [
    {"__ndarray__": True, "dtype": "<f4", "shape": [1, 3]},  # no data
    {"__ndarray__": True, "dtype": "not-a-dtype", "shape": [1], "data": b"\0" * 4},
    {"__ndarray__": True, "dtype": "<f4", "shape": "x", "data": b""},
    {"__ndarray__": True, "dtype": "<f4", "shape": [-1], "data": b""},
    {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8},
])
def test_a_malformed_array_is_the_clients_error_not_the_servers(caplog, array):
    with PolicyServer(TinyPolicy(seed=3)) as s, caplog.at_level(logging.WARNING, "tvaudit.policies.server"):
        body = message(obs={"state": array}, instructions=INSTR[:1])
        status, reply = raw(s, "POST", "/infer", {"Content-Length": str(len(body))}, body)
        assert status == 400 and "malformed array in message" in reply["error"]
    assert "Traceback" not in caplog.text
