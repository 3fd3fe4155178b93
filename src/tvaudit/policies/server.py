"""Hold one policy resident and answer batched inference and in-place edits over HTTP.

A large VLA lives in its own process, venv or GPU machine; the audit engine
talks to it through `RemotePolicy` (client.py). The server applies a
weights-layer edit in place and reverts it exactly, so an alpha sweep never
reloads a checkpoint.

Endpoints (msgpack bodies, see protocol.py):
  GET  /health      -> policy metadata (chunk_size, action_dim, obs_spec, active edit)
  POST /infer       {obs, instructions, edit_id} -> actions [B, chunk, action_dim]
  POST /reset       -> forget per-episode state
  POST /apply_edit  {spec} -> edit_id      (one edit at a time)
  POST /clear_edit  -> whether an edit was reverted
  POST /claim       {owner} -> reserve the server for one rollout worker (lapses after lease_s idle)
  POST /release     {owner} -> give the claim up

Edits are server-wide state; every infer names the edit id its client expects,
so a client never silently gets actions from a policy another client edited.
All policy calls are serialized by one lock.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Protocol

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.policies.base import EditablePolicy, Policy
from tvaudit.policies.protocol import (
    CONTENT_TYPE,
    PROTOCOL_VERSION,
    ArraySpec,
    ObsSpec,
    check_version,
    decode,
    encode,
    obs_spec_to_wire,
    validate_obs,
)


class EditHandle(Protocol):
    def revert(self) -> None: ...


# editor(policy, spec as plain dict) -> handle whose revert() restores the weights bitwise
Editor = Callable[[Policy, Mapping[str, Any]], EditHandle]


def weights_editor(policy: Policy, spec: Mapping[str, Any]) -> EditHandle:
    """Apply a tvaudit.vectors EditSpec (paths as seen by the server) to the policy's live weights."""
    if not isinstance(policy, EditablePolicy):
        raise TvauditError(f"policy {type(policy).__name__} exposes no weights(); it cannot be edited in place")
    try:
        from tvaudit.vectors import apply_inplace
        from tvaudit.vectors.spec import parse_spec
    except ImportError as e:
        raise TvauditError(f"this tvaudit has no weights-layer edits ({e})") from e
    return apply_inplace(policy.weights(), parse_spec(dict(spec), where="apply_edit"))


def edit_id(spec: Mapping[str, Any]) -> str:
    """Content hash of an edit spec (canonical JSON), to detect a stale client."""
    canonical = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def declared_obs_spec(policy: Policy) -> ObsSpec | None:
    """The policy's `obs_spec` attribute: key -> ArraySpec or (shape, dtype)."""
    raw = getattr(policy, "obs_spec", None)
    if raw is None:
        return None
    spec = {}
    for k, v in dict(raw).items():
        spec[k] = v if isinstance(v, ArraySpec) else ArraySpec(tuple(int(s) for s in v[0]), str(np.dtype(v[1])))
    return spec


class PolicyServer:
    def __init__(
        self,
        policy: Policy,
        host: str = "127.0.0.1",
        port: int = 0,
        obs_spec: ObsSpec | None = None,
        editor: Editor = weights_editor,
        request_timeout: float = 60.0,
        metadata: Mapping[str, Any] | None = None,
        lease_s: float = 120.0,
    ):
        self.policy = policy
        self.obs_spec = obs_spec if obs_spec is not None else declared_obs_spec(policy)
        self.editor = editor
        self.metadata = dict(metadata or {})
        self._lock = threading.Lock()
        self._edit: tuple[str, dict, EditHandle] | None = None
        self._lease_s = float(lease_s)
        self._owner: tuple[str, float] | None = None  # (client id, time of its last request)
        self._thread: threading.Thread | None = None
        self._httpd = ThreadingHTTPServer((host, port), _make_handler(self, request_timeout))
        self._httpd.daemon_threads = True

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

    # --- operations (the HTTP handler calls these) ---

    def health(self) -> dict:
        with self._lock:
            active = None if self._edit is None else {"edit_id": self._edit[0], "spec": self._edit[1]}
        return {
            "policy": type(self.policy).__name__,
            "chunk_size": int(self.policy.chunk_size),
            "action_dim": getattr(self.policy, "action_dim", None),
            "obs_spec": None if self.obs_spec is None else obs_spec_to_wire(self.obs_spec),
            "editable": isinstance(self.policy, EditablePolicy) or self.editor is not weights_editor,
            "edit": active,
            "metadata": self.metadata,
        }

    def infer(self, obs: Any, instructions: Any, expected_edit: str | None) -> np.ndarray:
        obs, instructions = validate_obs(obs, instructions, self.obs_spec)
        with self._lock:
            current = None if self._edit is None else self._edit[0]
            if expected_edit != current:
                raise TvauditError(
                    f"edit mismatch: the client expects edit {expected_edit}, the server has {current}; "
                    "another client changed the server's edit (run one condition per server at a time)"
                )
            actions = np.asarray(self.policy.predict(obs, instructions))
        want = (len(instructions), int(self.policy.chunk_size), getattr(self.policy, "action_dim", None))
        if actions.ndim != 3 or actions.shape[:2] != want[:2] or want[2] not in (None, actions.shape[2]):
            raise TvauditError(
                f"policy {type(self.policy).__name__} returned actions of shape {actions.shape}, expected {want}"
            )
        return actions

    def reset(self) -> None:
        with self._lock:
            self.policy.reset()

    def apply_edit(self, spec: Any) -> str:
        if not isinstance(spec, Mapping):
            raise TvauditError(f"edit spec must be a dict, got {type(spec).__name__}")
        spec = dict(spec)
        with self._lock:
            if self._edit is not None:
                raise TvauditError(f"edit {self._edit[0]} is already applied; clear_edit() before applying another")
            handle = self.editor(self.policy, spec)
            eid = edit_id(spec)
            self._edit = (eid, spec, handle)
        return eid

    def touch(self, owner: Any) -> None:
        """A request from `owner` renews its claim."""
        with self._lock:
            if owner is not None and self._owner is not None and self._owner[0] == owner:
                self._owner = (owner, time.monotonic())

    def claim(self, owner: Any) -> bool:
        """Reserve this server for one client (one rollout worker); a claim idle for lease_s lapses."""
        if not isinstance(owner, str) or not owner:
            raise TvauditError("claim needs an owner id (a non-empty string)")
        now = time.monotonic()
        with self._lock:
            if self._owner is not None and self._owner[0] != owner and now - self._owner[1] < self._lease_s:
                raise TvauditError(
                    f"claimed by another client (idle {now - self._owner[1]:.0f} s, lease {self._lease_s:g} s); "
                    "run one rollout worker per policy server"
                )
            self._owner = (owner, now)
        return True

    def release(self, owner: Any) -> bool:
        """Give up `owner`'s claim (a client closing); True iff it held the server."""
        with self._lock:
            if self._owner is None or self._owner[0] != owner:
                return False
            self._owner = None
        return True

    def clear_edit(self) -> bool:
        with self._lock:
            if self._edit is None:
                return False
            self._edit[2].revert()
            self._edit = None
        return True

    # --- lifecycle ---

    def serve_forever(self) -> None:
        self._httpd.serve_forever()

    def start(self) -> PolicyServer:
        """Serve in a background thread (tests, notebooks); returns self."""
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, name="tvaudit-policy-server", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join()
            self._thread = None
        self._httpd.server_close()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _make_handler(server: PolicyServer, request_timeout: float) -> type[BaseHTTPRequestHandler]:
    routes: dict[str, Callable[[dict], Any]] = {
        "/infer": lambda m: server.infer(m.get("obs"), m.get("instructions"), m.get("edit_id")),
        "/reset": lambda m: server.reset(),
        "/apply_edit": lambda m: server.apply_edit(m.get("spec")),
        "/clear_edit": lambda m: server.clear_edit(),
        "/claim": lambda m: server.claim(m.get("owner")),
        "/release": lambda m: server.release(m.get("owner")),
    }

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive: one connection per client
        timeout = request_timeout  # a stalled client frees its thread

        def log_message(self, format: str, *args: Any) -> None:  # quiet; errors go back to the client
            pass

        def _reply(self, status: int, payload: dict) -> None:
            body = encode({"protocol": PROTOCOL_VERSION, **payload})
            self.send_response(status)
            self.send_header("Content-Type", CONTENT_TYPE)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _run(self, fn: Callable[[], Any]) -> None:
            try:
                self._reply(200, {"ok": True, "result": fn()})
            except TvauditError as e:
                self._reply(400, {"ok": False, "error": str(e)})
            except Exception as e:  # a policy bug: report it to the client, keep serving
                tb = traceback.format_exc(limit=5)
                self._reply(500, {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": tb})

        def do_GET(self) -> None:
            if self.path != "/health":
                self._reply(404, {"ok": False, "error": f"no endpoint GET {self.path}; try GET /health"})
                return
            self._run(server.health)

        def do_POST(self) -> None:
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
            route = routes.get(self.path)
            if route is None:
                self._reply(404, {"ok": False, "error": f"no endpoint POST {self.path}; known: {sorted(routes)}"})
                return

            def call() -> Any:
                message = decode(body)
                if not isinstance(message, dict):
                    raise TvauditError("request body must be a msgpack map")
                check_version(message.get("protocol"), "the client")
                server.touch(message.get("owner"))
                return route(message)

            self._run(call)

    return Handler
