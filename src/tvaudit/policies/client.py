"""A Policy that lives behind a `tvaudit serve` policy server.

RemotePolicy is used exactly like a local policy by the rollout engine
(predict(obs, instructions, slots) / reset(seeds) / chunk_size / stochastic),
plus apply_edit(spec) -> handle with revert() and clear_edit(), which edit the
served policy's weights in place. It sends the server's shared token (given,
or from TVAUDIT_SERVE_TOKEN) with every request, keeps one keep-alive HTTP
connection and can be pickled (to Ray workers): the connection is reopened on
first use.

Its weights live on the server: weights() returns a ServedWeights handle, and
`apply_edit(weights, spec)` below is the edit applier that works for local
weights and served ones alike (the rollout runtime's `edit_applier`).
"""

from __future__ import annotations

import atexit
import http.client
import socket
import threading
import uuid
from collections.abc import Iterator, Mapping, Sequence
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.policies.base import EditablePolicy
from tvaudit.policies.protocol import (
    CONTENT_TYPE,
    PROTOCOL_VERSION,
    TOKEN_ENV,
    ObsSpec,
    bearer,
    check_version,
    decode,
    encode,
    obs_spec_from_wire,
    resolve_token,
)

# a reused keep-alive connection that the server closed shows up as one of these
_STALE = (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError)


class RemoteEdit:
    """Handle of an edit applied on the server; revert() clears it there."""

    def __init__(self, policy: RemotePolicy, edit_id: str):
        self.policy = policy
        self.edit_id = edit_id

    def revert(self) -> None:
        if self.policy.edit_id != self.edit_id:
            raise TvauditError(f"edit {self.edit_id} is no longer the active edit on {self.policy.url}")
        self.policy.clear_edit()


class ServedWeights:
    """Stands for the weights of a served policy; edits go to the server, tensors never travel."""

    def __init__(self, policy: RemotePolicy):
        self.policy = policy

    def _refuse(self, *_: Any) -> Any:
        raise TvauditError(
            f"the weights of the policy served at {self.policy.url} live on the server; edit them with "
            "tvaudit.policies.client:apply_edit (the runtime's edit_applier), not tensor by tensor"
        )

    __getitem__ = __setitem__ = __delitem__ = __len__ = _refuse

    def __iter__(self) -> Iterator[str]:
        return self._refuse()

    def keys(self) -> Any:
        return self._refuse()


def apply_edit(weights: Any, spec: Any) -> Any:
    """Edit applier for local and served policies: returns a handle whose revert() undoes the edit exactly."""
    if isinstance(weights, ServedWeights):
        return weights.policy.apply_edit(spec)
    from tvaudit.vectors import apply_inplace

    return apply_inplace(weights, spec)


class RemotePolicy(EditablePolicy):
    def __init__(self, url: str, timeout: float = 120.0, claim: bool = False, token: str | None = None):
        parts = urlsplit(url if "://" in url else f"http://{url}")
        if parts.scheme != "http" or not parts.hostname:
            raise TvauditError(f"policy server url {url!r} must look like http://HOST:PORT")
        self.url = f"http://{parts.hostname}:{parts.port or 80}"
        self._host, self._port = parts.hostname, parts.port or 80
        self.timeout = float(timeout)
        self._conn: http.client.HTTPConnection | None = None
        self._lock = threading.Lock()
        self.owner: str | None = None
        self._headers = {"Content-Type": CONTENT_TYPE, **bearer(resolve_token(token))}
        info = self.health()
        if not info.get("authorized"):
            sent = "the token sent was refused" if "Authorization" in self._headers else "none was sent"
            raise TvauditError(f"the policy server at {self.url} requires its shared token ({sent}); set "
                               f"{TOKEN_ENV} to the server's --token (or pass token= in Python)")
        self.name = info["policy"]
        self.chunk_size = int(info["chunk_size"])
        self.action_dim = info["action_dim"]
        self.stochastic = bool(info["stochastic"])
        self.max_batch, self.max_body = int(info["max_batch"]), int(info["max_body"])
        self.obs_spec: ObsSpec | None = None if info["obs_spec"] is None else obs_spec_from_wire(info["obs_spec"])
        self.metadata = info["metadata"]
        # adopt the server's current edit, so that a reconnecting client sees what is applied
        self.edit_id: str | None = None if info["edit"] is None else info["edit"]["edit_id"]
        if claim:  # reserve the server for this worker; every later request renews the claim
            self.owner = uuid.uuid4().hex
            self._call("/claim", {})
            atexit.register(self.close)  # a run stopped with Ctrl-C frees its server at once

    # --- Policy ---

    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        return self._call("/infer", {"obs": obs, "instructions": list(instructions), "edit_id": self.edit_id,
                                     "slots": None if slots is None else list(slots)})

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        self._call("/reset", {"seeds": None if seeds is None else list(seeds)})

    # --- edits ---

    def weights(self) -> ServedWeights:  # type: ignore[override]
        return ServedWeights(self)

    def apply_edit(self, spec: Any) -> RemoteEdit:
        """Apply `spec` (a tvaudit.vectors EditSpec or its dict) in place on the server."""
        wire = spec.model_dump(mode="json") if hasattr(spec, "model_dump") else dict(spec)
        self.edit_id = self._call("/apply_edit", {"spec": wire})
        return RemoteEdit(self, self.edit_id)

    def clear_edit(self) -> bool:
        """Revert the server's edit (if any); True iff one was reverted."""
        reverted = self._call("/clear_edit", {})
        self.edit_id = None
        return reverted

    def health(self) -> dict:
        return self._request("GET", "/health", None)

    # --- transport ---

    def _call(self, path: str, payload: Mapping[str, Any]) -> Any:
        body = encode({"protocol": PROTOCOL_VERSION, "owner": self.owner, **payload})
        if len(body) > self.max_body:  # the server would refuse it (413) after a long upload
            raise TvauditError(f"a {path} request of {len(body)} bytes exceeds the limit of {self.max_body} bytes of "
                               f"the policy server at {self.url} (its --max-body-mb); send smaller batches")
        return self._request("POST", path, body)

    def _request(self, method: str, path: str, body: bytes | None) -> Any:
        with self._lock:
            for attempt in (0, 1):
                reused = self._conn is not None
                if self._conn is None:
                    self._conn = http.client.HTTPConnection(self._host, self._port, timeout=self.timeout)
                try:
                    self._conn.request(method, path, body=body, headers=self._headers)
                    resp = self._conn.getresponse()
                    raw = resp.read()
                    break
                except _STALE as e:
                    self._drop()
                    if reused and attempt == 0:
                        continue
                    raise TvauditError(f"policy server {self.url} closed the connection during {path} ({e})") from e
                except (TimeoutError, socket.timeout) as e:
                    self._drop()
                    raise TvauditError(
                        f"policy server {self.url} did not answer {method} {path} within {self.timeout:g} s; "
                        "raise the client timeout or check the server"
                    ) from e
                except OSError as e:
                    self._drop()
                    raise TvauditError(
                        f"cannot reach policy server {self.url} ({e}); start one with `tvaudit serve ...`"
                    ) from e
        if resp.getheader("Content-Type") != CONTENT_TYPE:
            raise TvauditError(f"{self.url}{path} answered {resp.status} with a non-tvaudit body; is it a tvaudit server?")
        message = decode(raw)
        check_version(message.get("protocol"), f"the server at {self.url}")
        if not message.get("ok"):
            raise TvauditError(f"policy server {self.url}{path}: {message.get('error')}")
        return message.get("result")

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        """Release this client's claim (if any) and close the connection."""
        if self.owner is not None:
            self.timeout = min(self.timeout, 5.0)  # at exit, never wait long on a hung server
            self._drop()
            try:
                self._call("/release", {})
            except TvauditError:
                pass  # the server is gone or restarted: nothing left to release
            self.owner = None
        with self._lock:
            self._drop()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_conn"] = None
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()


def claim_server(urls: Sequence[str], timeout: float, token: str | None = None) -> RemotePolicy:
    """The first of `urls` whose server this process can claim."""
    refused = []
    for u in urls:
        try:
            return RemotePolicy(u, timeout=timeout, claim=True, token=token)
        except TvauditError as e:
            refused.append(str(e))
    raise TvauditError(f"no policy server could be claimed ({len(urls)} tried): " + "; ".join(refused))
