"""Hold one policy resident and answer batched inference and in-place edits over HTTP.

A large VLA lives in its own process, venv or GPU machine; the audit engine
talks to it through `RemotePolicy` (client.py). The server applies a
weights-layer edit in place and reverts it exactly, so an alpha sweep never
reloads a checkpoint.

Endpoints (msgpack bodies, see protocol.py):
  GET  /health      -> policy metadata (chunk_size, action_dim, obs_spec, stochastic, caps, active edit);
                       without the token (when one is set) only that a token is required
  POST /infer       {obs, instructions, edit_id, slots} -> actions [B, chunk, action_dim]
  POST /reset       {seeds} -> start a lockstep batch: slot s draws its noise from seeds[s]
  POST /apply_edit  {spec} -> edit_id      (one edit at a time; paths only under the allowed dirs)
  POST /clear_edit  -> whether an edit was reverted
  POST /claim       {owner} -> reserve the server for one rollout worker (lapses after lease_s idle)
  POST /release     {owner} -> give the claim up

Edits are server-wide state; every infer names the edit id its client expects,
so a client never silently gets actions from a policy another client edited,
and while a client holds the claim no other client may infer, reset or edit.
All policy calls are serialized by one lock, so a batch is capped (max_batch)
to bound how long one request holds it; bodies are capped too, read with a
short socket timeout, and a reply never carries a traceback (the log does).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.policies.allowed_paths import AllowedDirs
from tvaudit.policies.base import EditablePolicy, Policy
from tvaudit.policies.protocol import (
    CONTENT_TYPE,
    DEFAULT_MAX_BATCH,
    PROTOCOL_VERSION,
    TOKEN_ENV,
    ArraySpec,
    ObsSpec,
    check_version,
    decode,
    encode,
    obs_spec_to_wire,
    validate_obs,
    validate_seeds,
    validate_slots,
)

logger = logging.getLogger(__name__)
MIB = 1 << 20


class Refused(TvauditError):
    """A request the server answers with a specific HTTP status (401, 409, 413, 500)."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class EditHandle(Protocol):
    def revert(self) -> None: ...


# editor(policy, spec as plain dict) -> handle whose revert() restores the weights bitwise
Editor = Callable[[Policy, Mapping[str, Any]], EditHandle]


class WeightsEditor:
    """Apply a tvaudit.vectors EditSpec (paths as seen by the server) to the policy's live weights,
    reading only files under `allowed` (None: any path; only for a server on loopback)."""

    def __init__(self, allowed: AllowedDirs | None):
        self.allowed = allowed

    def __call__(self, policy: Policy, spec: Mapping[str, Any]) -> EditHandle:
        if not isinstance(policy, EditablePolicy):
            raise TvauditError(f"policy {type(policy).__name__} exposes no weights(); it cannot be edited in place")
        try:
            from tvaudit.vectors import apply_inplace
            from tvaudit.vectors.spec import parse_spec
        except ImportError as e:
            raise TvauditError(f"this tvaudit has no weights-layer edits ({e})") from e
        parsed = parse_spec(dict(spec), where="apply_edit")
        if self.allowed is not None:  # before anything is opened: goal and base too, read or not
            named = [getattr(parsed, field, None) for field in ("goal", "base")]
            self.allowed.check([*parsed.inputs(), *(p for p in named if p is not None)], "apply_edit")
        return apply_inplace(policy.weights(), parsed)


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


def is_loopback(host: str) -> bool:
    """True iff every address `host` resolves to is a loopback address (only this machine can connect)."""
    try:
        infos = socket.getaddrinfo(host, None)
    except (OSError, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def default_max_body(obs_spec: ObsSpec | None, max_batch: int) -> int:
    """Bytes of a body of `max_batch` rows of the declared observations, twice over (a float32 input
    may arrive as float64 and is cast), plus 1 MiB for instructions and framing; 64 MiB if undeclared."""
    if obs_spec is None:
        return 64 * MIB
    row = sum(int(np.prod(s.shape, dtype=np.int64)) * np.dtype(s.dtype).itemsize for s in obs_spec.values())
    return 2 * max_batch * row + MIB


class PolicyServer:
    """Serve `policy` on host:port.

    token: the shared secret every request but /health must carry (required unless the host is
    loopback). allow_dirs: where the default editor may read edit inputs (None: anywhere; only on
    loopback). max_batch: rows per /infer. max_body: bytes per request body (default:
    default_max_body). read_timeout: seconds a client may pause while sending a body.
    """

    def __init__(
        self,
        policy: Policy,
        host: str = "127.0.0.1",
        port: int = 0,
        obs_spec: ObsSpec | None = None,
        editor: Editor | None = None,
        request_timeout: float = 60.0,
        metadata: Mapping[str, Any] | None = None,
        lease_s: float = 120.0,
        token: str | None = None,
        allow_dirs: Sequence[str | Path] | None = None,
        max_batch: int = DEFAULT_MAX_BATCH,
        max_body: int | None = None,
        read_timeout: float = 10.0,
    ):
        if not is_loopback(host):
            if not token:
                raise TvauditError(f"a policy server on {host} needs a shared token (--token or {TOKEN_ENV}): "
                                   "without one anyone who reaches the port can edit and query the policy")
            if editor is None and allow_dirs is None:
                raise TvauditError(f"a policy server on {host} needs allow_dirs: the directories edits may read")
        if max_batch < 1:
            raise TvauditError(f"max_batch must be >= 1, got {max_batch}")
        self.policy = policy
        self.obs_spec = obs_spec if obs_spec is not None else declared_obs_spec(policy)
        self._custom_editor = editor is not None
        self.editor = editor if editor is not None else WeightsEditor(
            None if allow_dirs is None else AllowedDirs(allow_dirs))
        self.metadata = dict(metadata or {})
        self.token = token or None
        self.max_batch = int(max_batch)
        self.max_body = default_max_body(self.obs_spec, self.max_batch) if max_body is None else int(max_body)
        self._lock = threading.Lock()
        self._edit: tuple[str, dict, EditHandle] | None = None
        self._n_slots: int | None = None  # episode slots opened by the last reset(seeds); None: no seeds given
        self._lease_s = float(lease_s)
        self._owner: tuple[str, float] | None = None  # (client id, time of its last request)
        self._thread: threading.Thread | None = None
        self._httpd = _HTTPServer((host, port), _make_handler(self, request_timeout, read_timeout))
        self._httpd.daemon_threads = True

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

    # --- operations (the HTTP handler calls these) ---

    def health(self, authorized: bool = True) -> dict:
        if not authorized:  # open to liveness probes; nothing about the policy, its files or its edit
            return {"authorized": False, "token_required": True}
        with self._lock:
            active = None if self._edit is None else {"edit_id": self._edit[0], "spec": self._edit[1]}
        return {
            "authorized": True,
            "token_required": self.token is not None,
            "policy": type(self.policy).__name__,
            "chunk_size": int(self.policy.chunk_size),
            "action_dim": getattr(self.policy, "action_dim", None),
            "stochastic": bool(getattr(self.policy, "stochastic", False)),
            "obs_spec": None if self.obs_spec is None else obs_spec_to_wire(self.obs_spec),
            "max_batch": self.max_batch,
            "max_body": self.max_body,
            "editable": isinstance(self.policy, EditablePolicy) or self._custom_editor,
            "edit": active,
            "metadata": self.metadata,
        }

    def infer(self, obs: Any, instructions: Any, expected_edit: str | None, slots: Any = None,
              owner: Any = None) -> np.ndarray:
        if isinstance(instructions, list) and len(instructions) > self.max_batch:
            raise Refused(413, f"a batch of {len(instructions)} rows exceeds this server's limit of {self.max_batch} "
                               "(tvaudit serve --max-batch); send smaller batches")
        obs, instructions = validate_obs(obs, instructions, self.obs_spec)
        with self._lock:
            self._admit(owner)
            # without seeds a slot stands for its own index; bounded so that no request opens endless streams
            n_slots = self.max_batch if self._n_slots is None else self._n_slots
            slots = validate_slots(slots, len(instructions), n_slots)
            current = None if self._edit is None else self._edit[0]
            if expected_edit != current:
                raise TvauditError(
                    f"edit mismatch: the client expects edit {expected_edit}, the server has {current}; "
                    "another client changed the server's edit (run one condition per server at a time)"
                )
            actions = np.asarray(self.policy.predict(obs, instructions, slots))
        want = (len(instructions), int(self.policy.chunk_size), getattr(self.policy, "action_dim", None))
        if actions.ndim != 3 or actions.shape[:2] != want[:2] or want[2] not in (None, actions.shape[2]):
            raise TvauditError(
                f"policy {type(self.policy).__name__} returned actions of shape {actions.shape}, expected {want}"
            )
        bad = np.flatnonzero(~np.isfinite(actions).reshape(len(actions), -1).all(axis=1))
        if bad.size:  # never hand NaN / inf to an env: the episodes must end as errors, not as failures
            raise Refused(500, f"policy {type(self.policy).__name__} returned non-finite actions (NaN or inf) in "
                               f"batch rows {bad.tolist()} of {len(actions)}; no actions were returned")
        return actions

    def reset(self, seeds: Any = None, owner: Any = None) -> None:
        seeds = validate_seeds(seeds)
        with self._lock:
            self._admit(owner)
            self.policy.reset(seeds)
            self._n_slots = None if seeds is None else len(seeds)

    def apply_edit(self, spec: Any, owner: Any = None) -> str:
        if not isinstance(spec, Mapping):
            raise TvauditError(f"edit spec must be a dict, got {type(spec).__name__}")
        spec = dict(spec)
        with self._lock:
            self._admit(owner)
            if self._edit is not None:
                raise TvauditError(f"edit {self._edit[0]} is already applied; clear_edit() before applying another")
            handle = self.editor(self.policy, spec)
            eid = edit_id(spec)
            self._edit = (eid, spec, handle)
        return eid

    def clear_edit(self, owner: Any = None) -> bool:
        with self._lock:
            self._admit(owner)
            if self._edit is None:
                return False
            self._edit[2].revert()
            self._edit = None
        return True

    def _admit(self, owner: Any) -> None:
        """Under the lock: refuse a client other than the holder of an unexpired claim; renew the holder's."""
        now = time.monotonic()
        if self._owner is None:
            return
        holder, last = self._owner
        if owner == holder:
            self._owner = (holder, now)
        elif now - last < self._lease_s:
            raise Refused(409, f"claimed by another client (idle {now - last:.0f} s, lease {self._lease_s:g} s); "
                               "run one rollout worker per policy server")

    def claim(self, owner: Any) -> bool:
        """Reserve this server for one client (one rollout worker); a claim idle for lease_s lapses."""
        if not isinstance(owner, str) or not owner:
            raise TvauditError("claim needs an owner id (a non-empty string)")
        with self._lock:
            self._admit(owner)
            self._owner = (owner, time.monotonic())
        return True

    def release(self, owner: Any) -> bool:
        """Give up `owner`'s claim (a client closing); True iff it held the server."""
        with self._lock:
            if self._owner is None or self._owner[0] != owner:
                return False
            self._owner = None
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


class _HTTPServer(ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        error = sys.exc_info()[1]
        if isinstance(error, ConnectionError | TimeoutError):  # the client went away: not a server fault
            logger.warning("policy server: connection from %s ended: %s", client_address[0], error)
        else:
            logger.exception("policy server: request from %s failed", client_address[0])


def _make_handler(server: PolicyServer, request_timeout: float, read_timeout: float) -> type[BaseHTTPRequestHandler]:
    routes: dict[str, Callable[[dict], Any]] = {
        "/infer": lambda m: server.infer(m.get("obs"), m.get("instructions"), m.get("edit_id"), m.get("slots"),
                                         m.get("owner")),
        "/reset": lambda m: server.reset(m.get("seeds"), m.get("owner")),
        "/apply_edit": lambda m: server.apply_edit(m.get("spec"), m.get("owner")),
        "/clear_edit": lambda m: server.clear_edit(m.get("owner")),
        "/claim": lambda m: server.claim(m.get("owner")),
        "/release": lambda m: server.release(m.get("owner")),
    }

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive: one connection per client
        timeout = request_timeout  # a stalled client frees its thread

        def log_message(self, format: str, *args: Any) -> None:  # quiet; errors go back to the client
            pass

        def _send(self, status: int, body: bytes) -> None:
            self.send_response(status)
            self.send_header("Content-Type", CONTENT_TYPE)
            self.send_header("Content-Length", str(len(body)))
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(body)

        def _run(self, fn: Callable[[], Any]) -> None:
            try:
                status, body = 200, encode({"protocol": PROTOCOL_VERSION, "ok": True, "result": fn()})
            except Refused as e:
                status, body = e.status, self._error(str(e))
            except TvauditError as e:
                status, body = 400, self._error(str(e))
            except Exception as e:  # a policy bug: the client gets one line, the server's log the traceback
                logger.exception("policy server: %s failed", self.path)
                status, body = 500, self._error(f"{type(e).__name__}: {e} (traceback in the server's log)")
            self._send(status, body)

        @staticmethod
        def _error(message: str) -> bytes:
            return encode({"protocol": PROTOCOL_VERSION, "ok": False, "error": message})

        def _authorized(self) -> bool:
            if server.token is None:
                return True
            scheme, _, value = self.headers.get("Authorization", "").partition(" ")
            return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), server.token.encode())

        def _body(self) -> bytearray:
            """The request body, as announced by Content-Length; Refused when absent, malformed, too
            large or shorter than announced (a pause of read_timeout counts as short)."""
            if self.headers.get("Transfer-Encoding"):
                raise Refused(400, "chunked request bodies are not supported; send a Content-Length")
            values = {v.strip() for v in self.headers.get_all("Content-Length") or []}
            if len(values) != 1:
                raise Refused(400, "the request needs one Content-Length header" if not values
                              else "the request has conflicting Content-Length headers")
            (value,) = values
            if not re.fullmatch(r"[0-9]{1,20}", value):
                raise Refused(400, f"Content-Length {value[:32]!r} is not a byte count")
            n = int(value)
            if n > server.max_body:
                raise Refused(413, f"a request body of {n} bytes exceeds this server's limit of {server.max_body} "
                                   "bytes (tvaudit serve --max-body-mb); send smaller batches")
            body, got = bytearray(n), 0
            deadline = time.monotonic() + request_timeout
            self.connection.settimeout(read_timeout)
            try:
                view = memoryview(body)
                while got < n and time.monotonic() < deadline:
                    k = self.rfile.readinto1(view[got:])
                    if not k:
                        break
                    got += k
            except OSError:  # a pause longer than read_timeout, or the client went away
                pass
            finally:
                self.connection.settimeout(request_timeout)
            if got < n:
                raise Refused(400, f"the request body ended after {got} of the {n} bytes its Content-Length announced")
            return body

        def do_GET(self) -> None:
            if self.path != "/health":
                self._send(404, self._error(f"no endpoint GET {self.path}; try GET /health"))
                return
            authorized = self._authorized()
            self._run(lambda: server.health(authorized))

        def do_POST(self) -> None:
            try:
                if not self._authorized():
                    raise Refused(401, f"missing or wrong token: this server answers only requests with "
                                       f"`Authorization: Bearer <token>` (its --token / {TOKEN_ENV})")
                body = self._body()
            except Refused as e:
                self.close_connection = True  # the body is not (all) read: the stream is out of step
                self._send(e.status, self._error(str(e)))
                return
            route = routes.get(self.path)
            if route is None:
                self._send(404, self._error(f"no endpoint POST {self.path}; known: {sorted(routes)}"))
                return

            def call() -> Any:
                message = decode(body)
                if not isinstance(message, dict):
                    raise TvauditError("request body must be a msgpack map")
                check_version(message.get("protocol"), "the client")
                return route(message)

            self._run(call)

    return Handler
