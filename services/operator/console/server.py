"""The operator console: an aiohttp HTTP + WebSocket server for the browser page.

The operator node creates one :class:`ConsoleServer`, starts it, and feeds it from its
Zenoh callbacks (``publish_frame`` / ``publish_status`` / ``publish_overlay`` /
``publish_map``, safe from any thread).  Browser clicks and start / pause commands come
back through ``on_click(u, v, frame_seq)`` and ``on_command(name)``.

The server runs its own asyncio loop in a background thread, so it does not care how the
node is written.  Everything the server sends is newest-only: each browser has a set of
"dirty" streams and is sent the latest value of each when it is ready for more; FPV
frames additionally wait for the page's ``frame_ack`` (at most ``frame_window`` frames in
flight), so a slow browser or link skips frames instead of building up a backlog.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import ssl
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote, urlsplit

from aiohttp import WSCloseCode, WSMsgType, web

from services.operator.console.protocol import (
    MAX_CLIENT_MESSAGE_BYTES,
    Click,
    Command,
    FrameAck,
    FrameMeta,
    RejectReason,
    Rejected,
    encode_frame,
    parse_client_message,
    to_json_message,
)

__all__ = ["ConsoleConfig", "ConsoleServer", "is_loopback", "generate_token"]

log = logging.getLogger("htp.operator.console")

STATIC_DIR = Path(__file__).with_name("static")
MIN_TOKEN_LENGTH = 16  # characters
_JSON_STREAMS = ("status", "overlay", "map")


@dataclass(frozen=True)
class ConsoleConfig:
    """Limits and timing of the console server."""

    max_message_bytes: int = MAX_CLIENT_MESSAGE_BYTES  # largest accepted browser message, bytes
    max_clients: int = 8  # concurrent browser connections
    frame_window: int = 2  # unacknowledged FPV frames in flight per browser
    frame_ack_timeout_s: float = 2.0  # s; after this an unacknowledged window is reopened
    max_clicks_per_s: float = 20.0  # per browser; faster clicks are rejected (rate_limited)
    heartbeat_s: float = 5.0  # s between WebSocket pings; a dead peer is dropped after ~2x
    max_rejects_logged: int = 20  # per connection; later rejections are only counted
    max_rejects_per_connection: int = 500  # then the connection is closed (policy violation)

    def __post_init__(self):
        if self.max_message_bytes < 256:
            raise ValueError(f"max_message_bytes must be >= 256, got {self.max_message_bytes}")
        if self.max_clients < 1 or self.frame_window < 1:
            raise ValueError("max_clients and frame_window must be >= 1")
        if not (self.frame_ack_timeout_s > 0 and self.max_clicks_per_s > 0 and self.heartbeat_s > 0):
            raise ValueError("frame_ack_timeout_s, max_clicks_per_s and heartbeat_s must be > 0")


def is_loopback(bind: str) -> bool:
    """True if ``bind`` is ``localhost`` or a loopback address (127.0.0.0/8, ::1)."""
    if bind == "localhost":
        return True
    try:
        return ipaddress.ip_address(bind).is_loopback
    except ValueError:
        return False


def generate_token() -> str:
    """A fresh random access token (URL-safe, 32 characters)."""
    return secrets.token_urlsafe(24)


@dataclass
class _Client:
    """One browser connection; touched only on the server's loop thread."""

    id: int
    ws: web.WebSocketResponse
    peer: str
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    dirty: set = field(default_factory=set)
    replies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=32))
    in_flight: int = 0
    last_frame_sent_at: float = 0.0  # monotonic s
    last_frame_seq: int | None = None
    click_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    rejects: int = 0

    def mark(self, stream: str) -> None:
        self.dirty.add(stream)
        self.wake.set()


class ConsoleServer:
    """HTTP + WebSocket server for the operator console page.

    Parameters
    ----------
    bind, port:
        Listen address; ``port=0`` picks a free port (see :attr:`url` after :meth:`start`).
    on_click:
        ``on_click(u, v, frame_seq)`` for every valid click; ``u``, ``v`` in [0, 1]
        (fractions of the image width / height, origin top-left), ``frame_seq`` the seq of
        the frame the click was made on.
    on_command:
        ``on_command(name)`` with ``name`` in ``{"start", "pause"}``.
    token:
        Access token, required (>= 16 characters) when ``bind`` is not a loopback address;
        browsers must then open ``/?token=...`` (the :attr:`url` includes it).
    ssl_context:
        Serve HTTPS / WSS instead of plain HTTP.

    Callbacks run one at a time, in arrival order, on a worker thread of the console (not
    on the network loop), so a slow callback delays other callbacks but never the video.
    An exception in a callback is logged and counted, never fatal.
    """

    def __init__(
        self,
        bind: str = "127.0.0.1",
        port: int = 8080,
        on_click: Callable[[float, float, int], object] | None = None,
        on_command: Callable[[str], object] | None = None,
        token: str | None = None,
        *,
        config: ConsoleConfig = ConsoleConfig(),
        ssl_context: ssl.SSLContext | None = None,
    ):
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an integer in [0, 65535], got {port!r}")
        if token is not None and (not isinstance(token, str) or len(token) < MIN_TOKEN_LENGTH):
            raise ValueError(f"console token must be a string of at least {MIN_TOKEN_LENGTH} characters")
        if token is None and not is_loopback(bind):
            raise ValueError(
                f"the console binds {bind!r}, which is reachable from other hosts: give it an access "
                f"token (e.g. generate_token()); browsers then open the URL with ?token=..."
            )
        self.bind = bind
        self.port = port
        self.on_click = on_click
        self.on_command = on_command
        self.token = token
        self.config = config
        self.ssl_context = ssl_context

        self._lock = threading.Lock()  # guards _latest and _counters across threads
        self._latest: dict[str, object] = {}  # stream -> encoded message (bytes for frames, str for JSON)
        self._latest_frame_seq: int | None = None
        # Streams with a wake-up already scheduled on the loop: publishers from many threads
        # coalesce into one callback per stream instead of flooding the loop's queue.
        self._pending_marks: set[str] = set()
        self._counters: collections.Counter = collections.Counter()
        self._rejected: collections.Counter = collections.Counter()

        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._stop_event: asyncio.Event | None = None
        self._clients: dict[int, _Client] = {}
        self._next_client_id = 1
        self._actual_port: int | None = None
        self._callbacks: concurrent.futures.ThreadPoolExecutor | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 10.0) -> "ConsoleServer":
        """Bind and serve in a background thread; returns once listening. Raises
        ``OSError`` (e.g. port in use) or ``RuntimeError`` if already running."""
        if self._thread is not None:
            raise RuntimeError("console server already started")
        self._ready.clear()
        self._start_error = None
        self._callbacks = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="htp-console-cb")
        self._thread = threading.Thread(target=self._run, name="htp-console", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"console server did not start within {timeout} s")
        if self._start_error is not None:
            self._thread.join()
            self._thread = None
            self._callbacks.shutdown(wait=False)
            raise self._start_error
        log.info("operator console at %s", self.url)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Close every browser connection (code 1001, the pages reconnect by themselves)
        and stop serving. Safe to call twice; the server can be started again."""
        thread, loop = self._thread, self._loop
        if thread is None:
            return
        if loop is not None and self._stop_event is not None:
            try:
                loop.call_soon_threadsafe(self._stop_event.set)
            except RuntimeError:  # loop already closed
                pass
        thread.join(timeout)
        self._thread = None
        if self._callbacks is not None:
            self._callbacks.shutdown(wait=True, cancel_futures=False)
            self._callbacks = None

    def __enter__(self) -> "ConsoleServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._ready.is_set() and self._start_error is None

    @property
    def url(self) -> str:
        """The page's URL (with ``?token=`` when a token is set)."""
        host = self.bind
        if host in ("0.0.0.0", "::", ""):
            host = socket.gethostname()
        elif ":" in host:
            host = f"[{host}]"
        scheme = "https" if self.ssl_context else "http"
        port = self._actual_port if self._actual_port is not None else self.port
        query = f"?token={quote(self.token)}" if self.token else ""
        return f"{scheme}://{host}:{port}/{query}"

    def stats(self) -> dict:
        """Counters: ``clients``, ``connections``, ``frames_published``, ``frames_sent``,
        ``frames_skipped`` (newer frame sent instead), ``clicks``, ``commands``,
        ``callback_errors``, ``auth_failures``, ``rejected`` (per :class:`RejectReason`),
        ``rejected_total``."""
        with self._lock:
            out = dict(self._counters)
            out["rejected"] = {r.value: self._rejected.get(r.value, 0) for r in RejectReason}
            out["rejected_total"] = sum(self._rejected.values())
            out["clients"] = len(self._clients)
        for key in ("connections", "frames_published", "frames_sent", "frames_skipped", "clicks",
                    "commands", "callback_errors", "auth_failures"):
            out.setdefault(key, 0)
        return out

    # ------------------------------------------------------------------ publishing (any thread)
    def publish_frame(self, image: bytes, meta: Mapping) -> None:
        """Show an FPV frame: ``image`` is JPEG or PNG bytes; ``meta`` has ``seq, t, width,
        height, format`` (``"jpeg"`` / ``"png"``) and optionally ``stamp_ns``. Raises
        ``ValueError`` on a bad frame."""
        frame_meta = FrameMeta.from_mapping(meta)
        packet = encode_frame(image, frame_meta)
        with self._lock:
            self._latest["frame"] = packet
            self._latest_frame_seq = frame_meta.seq
            self._counters["frames_published"] += 1
        self._notify("frame")

    def publish_status(self, status: Mapping) -> None:
        """Flight status for the panel: ``speed`` (m/s), ``next_gate`` (0-based index or
        None), ``gates_passed``, ``gates_total``, ``collisions``, ``planner_status``,
        ``last_replan_ms``, ``mode``, ``t`` (sim s); optional ``mission`` (``"running"``,
        ``"paused"``, ``"finished"``, ...), ``replans``, ``gate_names``. Missing or
        non-finite figures show as a dash."""
        self._publish_json("status", status)

    def publish_overlay(self, overlay: Mapping) -> None:
        """Drawn over the FPV image, in normalized image coordinates ``[u, v]`` (fractions
        of width / height, origin top-left; may lie outside [0, 1]): ``guidance`` ``[u, v]``
        or None, ``path`` (the replanned trajectory) ``[[u, v], ...]``, optional
        ``reference`` ``[[u, v], ...]`` and ``frame_seq`` (the frame it was projected for)."""
        self._publish_json("overlay", overlay)

    def publish_map(self, top_down: Mapping) -> None:
        """The mini-map, world frame (x east, y north, m): ``world_size`` ``[x, y, (z)]``,
        ``gates`` ``[[x, y, yaw_rad], ...]`` (passing order), ``obstacles`` (observed:
        ``[[x, y], ...]`` points or ``{"center": [x, y], "size": [sx, sy], "yaw": rad}`` /
        ``{"center": [x, y], "radius": r}`` shapes), ``reference`` and ``trajectory``
        ``[[x, y], ...]``, ``vehicle`` ``[x, y, yaw_rad]``, optional ``guidance`` ``[x, y]``."""
        self._publish_json("map", top_down)

    def _publish_json(self, stream: str, payload: Mapping) -> None:
        text = to_json_message(stream, payload)
        with self._lock:
            self._latest[stream] = text
            self._counters[f"{stream}_published"] += 1
        self._notify(stream)

    def _notify(self, stream: str) -> None:
        loop = self._loop
        if loop is None:
            return
        with self._lock:
            if stream in self._pending_marks:
                return  # a wake-up is already queued; it will send the newest value
            self._pending_marks.add(stream)
        try:
            loop.call_soon_threadsafe(self._mark_all, stream)
        except RuntimeError:  # loop closing: the next connection gets the latest value anyway
            with self._lock:
                self._pending_marks.discard(stream)

    def _mark_all(self, stream: str) -> None:
        with self._lock:
            self._pending_marks.discard(stream)
        for client in self._clients.values():
            client.mark(stream)

    # ------------------------------------------------------------------ serving (loop thread)
    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # surfaced to start() if it happened while starting
            if not self._ready.is_set():
                self._start_error = exc
                self._ready.set()
            else:
                log.exception("console server loop failed")
        finally:
            self._loop = None
            with self._lock:
                self._pending_marks.clear()  # callbacks queued on the closed loop never run
            loop.close()

    async def _serve(self) -> None:
        self._stop_event = asyncio.Event()
        app = web.Application(middlewares=[self._security_headers])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/stats", self._stats_handler)
        app.router.add_static("/static/", STATIC_DIR, append_version=False)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=3.0)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.bind, self.port, ssl_context=self.ssl_context)
            await site.start()
            self._actual_port = runner.addresses[0][1]
            self._ready.set()
            await self._stop_event.wait()
            for client in list(self._clients.values()):
                await client.ws.close(code=WSCloseCode.GOING_AWAY, message=b"server stopping")
        finally:
            await runner.cleanup()

    @web.middleware
    async def _security_headers(self, request: web.Request, handler):
        response = await handler(request)
        # The page must not be framed by another site (a framed page could be tricked into
        # clicks that steer the drone), and it only talks to its own origin.
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers.setdefault(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' blob: data:; connect-src 'self' ws: wss:; "
            "style-src 'self'; script-src 'self'; frame-ancestors 'none'",
        )
        response.headers.setdefault("Cache-Control", "no-cache")
        return response

    def _authorized(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token", "")
        if hmac.compare_digest(given.encode(), self.token.encode()):
            return True
        with self._lock:
            self._counters["auth_failures"] += 1
        log.warning("console: refused %s %s from %s: missing or wrong token", request.method,
                    request.path, request.remote)
        return False

    def _unauthorized(self) -> web.Response:
        return web.Response(status=401, text="HTP console: missing or wrong access token; open the URL "
                                             "printed by the operator service (it ends in ?token=...)\n")

    async def _index(self, request: web.Request) -> web.StreamResponse:
        if not self._authorized(request):
            return self._unauthorized()
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _stats_handler(self, request: web.Request) -> web.StreamResponse:
        if not self._authorized(request):
            return self._unauthorized()
        return web.json_response(self.stats())

    def _same_origin(self, request: web.Request) -> bool:
        # Browsers send Origin on WebSocket handshakes; a page from another site must not
        # be able to drive the drone through a user's open console (cross-site WebSocket).
        origin = request.headers.get("Origin")
        if origin is None:
            return True  # not a browser (tests, tools); the token still applies
        return urlsplit(origin).netloc.lower() == request.host.lower()

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not self._authorized(request):
            return self._unauthorized()
        if not self._same_origin(request):
            log.warning("console: refused WebSocket from origin %r", request.headers.get("Origin"))
            return web.Response(status=403, text="cross-origin WebSocket refused\n")
        if len(self._clients) >= self.config.max_clients:
            return web.Response(status=503, text="too many console connections\n")
        # aiohttp's own limit is a backstop (it closes the connection with 1009); messages
        # above our limit but below it are rejected one by one, keeping the connection.
        # compress=False: JPEG / PNG do not deflate; compressing them only costs CPU.
        ws = web.WebSocketResponse(heartbeat=self.config.heartbeat_s, timeout=2.0, compress=False,
                                   max_msg_size=self.config.max_message_bytes * 16)
        await ws.prepare(request)
        client = _Client(self._next_client_id, ws, str(request.remote))
        self._next_client_id += 1
        self._clients[client.id] = client
        with self._lock:
            self._counters["connections"] += 1
            streams = [s for s in ("map", "status", "overlay", "frame") if s in self._latest]
        log.info("console: browser %d connected from %s", client.id, client.peer)
        client.replies.append(json.dumps({"type": "hello", "client": client.id,
                                          "max_message_bytes": self.config.max_message_bytes}))
        for stream in streams:
            client.dirty.add(stream)
        client.wake.set()
        sender = asyncio.get_running_loop().create_task(self._sender(client))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_text(client, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    self._reject(client, Rejected(RejectReason.BINARY, f"binary message of {len(msg.data)} bytes"))
                elif msg.type == WSMsgType.ERROR:
                    self._reject(client, Rejected(RejectReason.OVERSIZE, f"connection error: {ws.exception()!r}"))
                if client.rejects >= self.config.max_rejects_per_connection:
                    log.warning("console: closing browser %d after %d rejected messages", client.id, client.rejects)
                    await ws.close(code=WSCloseCode.POLICY_VIOLATION, message=b"too many invalid messages")
                    break
        except Exception:  # a broken connection must never take the server down
            log.exception("console: browser %d connection failed", client.id)
        finally:
            self._clients.pop(client.id, None)
            sender.cancel()
            try:
                await sender
            except (asyncio.CancelledError, Exception):
                pass
            log.info("console: browser %d disconnected", client.id)
        return ws

    def _on_text(self, client: _Client, data: str) -> None:
        try:
            message = parse_client_message(data, self.config.max_message_bytes)
        except Rejected as rejected:
            self._reject(client, rejected)
            return
        if isinstance(message, FrameAck):
            client.in_flight = max(0, client.in_flight - 1)
            if "frame" in client.dirty:
                client.wake.set()
        elif isinstance(message, Click):
            now = time.monotonic()
            window = client.click_times
            if len(window) >= self.config.max_clicks_per_s and now - window[-int(self.config.max_clicks_per_s)] < 1.0:
                self._reject(client, Rejected(RejectReason.RATE_LIMITED,
                                              f"more than {self.config.max_clicks_per_s:g} clicks per second"))
                return
            window.append(now)
            with self._lock:
                self._counters["clicks"] += 1
            log.info("console: click (u, v) = (%.4f, %.4f) on frame %d", message.u, message.v, message.frame_seq)
            client.replies.append(json.dumps({"type": "click_ack", "u": message.u, "v": message.v,
                                              "frame_seq": message.frame_seq}))
            client.wake.set()
            self._callback(self.on_click, message.u, message.v, message.frame_seq)
        elif isinstance(message, Command):
            with self._lock:
                self._counters["commands"] += 1
            log.info("console: command %s", message.name.value)
            self._callback(self.on_command, message.name.value)

    def _callback(self, fn, *args) -> None:
        if fn is None or self._callbacks is None:
            return

        def call():
            try:
                fn(*args)
            except Exception:
                with self._lock:
                    self._counters["callback_errors"] += 1
                log.exception("console: callback %r failed", getattr(fn, "__name__", fn))

        self._callbacks.submit(call)

    def _reject(self, client: _Client, rejected: Rejected) -> None:
        client.rejects += 1
        with self._lock:
            self._rejected[rejected.reason.value] += 1
        if client.rejects <= self.config.max_rejects_logged:
            log.warning("console: rejected message from browser %d: %s", client.id, rejected)
        elif client.rejects == self.config.max_rejects_logged + 1:
            log.warning("console: browser %d keeps sending invalid messages; counting only", client.id)
        client.replies.append(json.dumps({"type": "error", "reason": rejected.reason.value,
                                          "message": rejected.detail[:200]}))
        client.wake.set()

    async def _sender(self, client: _Client) -> None:
        ws = client.ws
        cfg = self.config
        try:
            while not ws.closed:
                try:
                    await asyncio.wait_for(client.wake.wait(), timeout=cfg.frame_ack_timeout_s / 2)
                except asyncio.TimeoutError:
                    pass
                client.wake.clear()
                while client.replies:
                    await ws.send_str(client.replies.popleft())
                for stream in _JSON_STREAMS:
                    if stream in client.dirty:
                        client.dirty.discard(stream)
                        with self._lock:
                            text = self._latest.get(stream)
                        if text is not None:
                            await ws.send_str(text)
                if "frame" not in client.dirty:
                    continue
                now = time.monotonic()
                if client.in_flight >= cfg.frame_window:
                    if now - client.last_frame_sent_at < cfg.frame_ack_timeout_s:
                        continue  # wait for an ack; newer frames overwrite the slot meanwhile
                    client.in_flight = 0  # the page stopped acknowledging (hidden tab, old page)
                client.dirty.discard("frame")
                with self._lock:
                    packet, seq = self._latest.get("frame"), self._latest_frame_seq
                if packet is None or seq == client.last_frame_seq:
                    continue
                skipped = 0
                if client.last_frame_seq is not None and seq > client.last_frame_seq:
                    skipped = seq - client.last_frame_seq - 1
                client.in_flight += 1
                client.last_frame_sent_at = now
                client.last_frame_seq = seq
                with self._lock:
                    self._counters["frames_sent"] += 1
                    self._counters["frames_skipped"] += skipped
                await ws.send_bytes(packet)
        except (ConnectionError, RuntimeError) as exc:  # peer went away mid-send
            log.debug("console: browser %d send stopped: %r", client.id, exc)
        except Exception:  # a sender that dies silently would leave a live but frozen page
            log.exception("console: sending to browser %d failed; closing its connection", client.id)
            await ws.close(code=WSCloseCode.INTERNAL_ERROR, message=b"server error")
