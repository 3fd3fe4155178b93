"""Serve one resident policy (policies.resident) over HTTP: batched inference and in-place edits.

A large VLA lives in its own process, venv or GPU machine; the audit engine talks to it through
`RemotePolicy` (client.py). This module is the transport: the endpoints, the token check, request bodies
(capped, read with a short socket timeout) and replies, which never carry a traceback (the log does).

Endpoints (msgpack bodies, see protocol.py):
  GET  /health      -> policy metadata (chunk_size, action_dim, obs_spec, stochastic, caps, active edit);
                       without the token (when one is set) only that a token is required
  POST /infer       {obs, instructions, edit_id, slots} -> actions [B, chunk, action_dim]
  POST /reset       {seeds} -> start a lockstep batch: slot s draws its noise from seeds[s]
  POST /apply_edit  {spec} -> edit_id      (one edit at a time; paths only under the allowed dirs)
  POST /clear_edit  -> whether an edit was reverted
  POST /claim       {owner} -> reserve the server for one rollout worker (lapses after lease_s idle)
  POST /release     {owner} -> give the claim up
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from tvaudit.errors import TvauditError
from tvaudit.policies.base import Policy
from tvaudit.policies.protocol import (
    CONTENT_TYPE,
    DEFAULT_MAX_BATCH,
    PROTOCOL_VERSION,
    TOKEN_ENV,
    ObsSpec,
    check_version,
    decode,
    encode,
)
from tvaudit.policies.resident import Editor, Refused, ResidentPolicy

logger = logging.getLogger(__name__)


def is_loopback(host: str) -> bool:
    """True iff every address `host` resolves to is a loopback address (only this machine can connect)."""
    try:
        infos = socket.getaddrinfo(host, None)
    except (OSError, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


class PolicyServer:
    """Serve `policy` on host:port; its state (edit, claim, slots) is `resident`, a ResidentPolicy.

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
        self.resident = ResidentPolicy(policy, obs_spec, editor, metadata, lease_s, token, allow_dirs, max_batch,
                                       max_body)
        self._thread: threading.Thread | None = None
        self._httpd = _HTTPServer((host, port), _make_handler(self.resident, request_timeout, read_timeout))
        self._httpd.daemon_threads = True

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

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


def _make_handler(server: ResidentPolicy, request_timeout: float, read_timeout: float) -> type[BaseHTTPRequestHandler]:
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
