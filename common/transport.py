"""Zenoh transport: sessions from a config file plus command-line flags, the HTP key space,
liveliness tokens, clean shutdown, and a small "bus" that every node uses so that no
message can kill a service.

Contracts (../shared/DESIGN.md): keys ``htp/<ns>/...``; every service takes ``--connect``,
``--listen`` (repeatable) and ``--ns``; multicast scouting is off unless a config file turns
it on; ``htp up`` runs a router on ``tcp/127.0.0.1:7447`` and services connect to it.

Session mode: a service that only connects (to a router) joins as a zenoh *client*; one that
listens is a *peer*.  Why: a zenoh 1.10 router does not forward between two peers that are
both connected to it (failover brokering is gone; peers are expected to mesh directly via
gossip), whereas it always forwards between clients.  With clients, "every service connects
to the router" works on one host and across hosts alike, and a service's liveliness token is
visible to everyone as soon as it reaches the router.  ``--zenoh-mode peer`` restores peer mode.

Zenoh Python 1.x API used here (checked against the installed ``zenoh/__init__.pyi``):
``zenoh.Config.from_file`` / ``insert_json5``, ``zenoh.open``, ``Session.declare_publisher``
(``congestion_control``, ``express``), ``declare_subscriber`` (callback or
``handlers.RingChannel``), ``declare_queryable``, ``Session.get`` (``payload``, ``timeout``),
``Query.reply`` / ``reply_err`` / ``drop``, ``Session.liveliness().declare_token``.

Sessions are opened in the process that uses them, never before a fork: zenoh runs its own
threads, which do not survive ``fork()``.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TypeVar

from common import messages as msgs

log = logging.getLogger("htp.transport")

DEFAULT_NS = "uav0"
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
SESSION_MODES = ("peer", "client", "router")


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the bus.

    ``mode``: zenoh mode (peer for services, router for ``htp router``); ``connect`` /
    ``listen``: endpoints like ``tcp/127.0.0.1:7447``; ``config_file``: a zenoh JSON5 config
    applied first (flags override it); ``ns``: the vehicle namespace.
    """

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    ns: str = DEFAULT_NS
    config_file: Path | None = None

    def __post_init__(self):
        if self.mode not in SESSION_MODES:
            raise ValueError(f"zenoh mode must be one of {SESSION_MODES}, got {self.mode!r}")
        check_ns(self.ns)
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT")


def check_ns(ns: str) -> str:
    """A namespace is one key chunk: non-empty, no '/', no wildcard or special characters."""
    if not ns or any(c in ns for c in "/*$?#@ "):
        raise ValueError(f"namespace must be a single key chunk (no '/', '*', '$', '?', '#', '@', spaces), got {ns!r}")
    return ns


def add_transport_arguments(parser: argparse.ArgumentParser, *, router: bool = False) -> None:
    """The shared transport flags of every service command (``--connect``, ``--listen``,
    ``--ns``, ``--zenoh-config``)."""
    g = parser.add_argument_group("transport (zenoh)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        + ("default: none)" if router else f"default: {DEFAULT_ROUTER_ENDPOINT} unless --listen is given)"))
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; "
                        + (f"default: {DEFAULT_ROUTER_ENDPOINT})" if router else "default: none)"))
    g.add_argument("--ns", default=os.environ.get("HTP_NS", DEFAULT_NS),
                   help=f"vehicle namespace: keys are htp/<ns>/... (default: {DEFAULT_NS})")
    names = ("--zenoh-config", "--config") if router else ("--zenoh-config",)
    g.add_argument(*names, dest="zenoh_config", type=Path, default=None, metavar="PATH",
                   help="zenoh JSON5 config file (e.g. deploy/configs/vehicle.json5); flags override it")
    if not router:
        g.add_argument("--zenoh-mode", choices=("auto", "peer", "client"), default="auto",
                       help="zenoh session mode; auto = client when only --connect is given (the router "
                            "forwards between its clients), else peer (default: auto)")


def transport_config_from_args(args: argparse.Namespace, *, router: bool = False) -> TransportConfig:
    """Build a TransportConfig from the flags of :func:`add_transport_arguments`.

    Without a config file or endpoints, a service connects to the local router
    (``tcp/127.0.0.1:7447``) and a router listens there.
    """
    connect = tuple(args.connect or ())
    listen = tuple(args.listen or ())
    if args.zenoh_config is None and not connect and not listen:
        if router:
            listen = (DEFAULT_ROUTER_ENDPOINT,)
        else:
            connect = (DEFAULT_ROUTER_ENDPOINT,)
    if router:
        mode = "router"
    else:
        mode = getattr(args, "zenoh_mode", "auto") or "auto"
        if mode == "auto":
            file_mode = _file_data(args.zenoh_config).get("mode") if args.zenoh_config else None
            if file_mode in ("peer", "client") and not connect and not listen:
                mode = file_mode
            else:
                mode = "client" if connect and not listen else "peer"
    return TransportConfig(mode=mode, connect=connect, listen=listen, ns=args.ns, config_file=args.zenoh_config)


def transport_args(tc: TransportConfig) -> list[str]:
    """The command-line flags that reproduce ``tc`` (for spawning child processes)."""
    out = ["--ns", tc.ns]
    if tc.mode in ("peer", "client"):
        out += ["--zenoh-mode", tc.mode]
    for ep in tc.connect:
        out += ["--connect", ep]
    for ep in tc.listen:
        out += ["--listen", ep]
    if tc.config_file is not None:
        out += ["--zenoh-config", str(tc.config_file)]
    return out


def zenoh_config(tc: TransportConfig):
    """A ``zenoh.Config`` for ``tc``: the file first, then mode, endpoints and our defaults."""
    import zenoh

    conf = zenoh.Config.from_file(str(tc.config_file)) if tc.config_file else zenoh.Config()
    from_file = _file_keys(tc.config_file)
    conf.insert_json5("mode", json.dumps(tc.mode))   # the file's mode when the flags left it on auto
    if "scouting.multicast.enabled" not in from_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if tc.connect or "connect.endpoints" not in from_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(tc.connect)))
    if tc.listen or "listen.endpoints" not in from_file:
        # An empty list keeps a peer from listening on every interface (zenoh's default).
        conf.insert_json5("listen/endpoints", json.dumps(list(tc.listen)))
    if "connect.retry" not in from_file:
        # Services may start before the router: keep retrying, quickly at first.
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000,
                                                       "period_increase_factor": 1.5}))
    if "connect.exit_on_failure" not in from_file:
        conf.insert_json5("connect/exit_on_failure", "false")
    if "connect.timeout_ms" not in from_file:
        conf.insert_json5("connect/timeout_ms", "-1")
    return conf


def _file_data(path: Path | None) -> dict:
    """A JSON5 config file as a dict, best effort (comment lines, unquoted keys, trailing
    commas: what our configs use); {} when it cannot be parsed here (zenoh still parses it)."""
    if path is None:
        return {}
    import re

    text = Path(path).read_text(encoding="utf-8")
    try:
        stripped = re.sub(r"(?m)^\s*//.*$", "", text)
        stripped = re.sub(r",(\s*[}\]])", r"\1", stripped)
        stripped = re.sub(r"(?m)([{,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', stripped)
        data = json.loads(stripped)
    except Exception:
        return {}
    return data if isinstance(data, dict) else {}


def _file_keys(path: Path | None) -> set[str]:
    """Dotted keys present in a JSON5 config file, so that flags only override what the
    file did not set."""
    data = _file_data(path)
    keys: set[str] = set()

    def walk(d, prefix):
        for k, v in d.items():
            keys.add(prefix + k)
            if isinstance(v, dict):
                walk(v, prefix + k + ".")

    walk(data, "")
    return keys


def open_session(tc: TransportConfig):
    """Open a zenoh session for ``tc`` (call it after any fork)."""
    import zenoh

    log.debug("opening zenoh %s session: connect=%s listen=%s config=%s", tc.mode, tc.connect, tc.listen,
              tc.config_file)
    return zenoh.open(zenoh_config(tc))


# --------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Keys:
    """The HTP key space of one namespace (contract table in DESIGN.md)."""

    ns: str = DEFAULT_NS

    def __post_init__(self):
        check_ns(self.ns)

    @property
    def prefix(self) -> str:
        return f"htp/{self.ns}"

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    def of(self, cls: type[msgs.Message]) -> str:
        """The key of a message class (EdfTile: the wildcard over all tiles)."""
        if cls is msgs.EdfTile:
            return self.edf_all
        if cls is msgs.Metrics:
            return self.metrics_all
        if cls.KEY is None:
            raise ValueError(f"{cls.__name__} has no key")
        return self.key(cls.KEY)

    state = property(lambda self: self.key("sim/state"))
    depth = property(lambda self: self.key("sim/depth"))
    fpv = property(lambda self: self.key("sim/fpv"))
    event = property(lambda self: self.key("sim/event"))
    edf_all = property(lambda self: self.key("map/edf/**"))
    click = property(lambda self: self.key("operator/click"))
    guidance = property(lambda self: self.key("operator/guidance"))
    replan = property(lambda self: self.key("planner/replan"))
    trajectory = property(lambda self: self.key("planner/trajectory"))
    everything = property(lambda self: self.key("**"))
    alive_all = property(lambda self: self.key("alive/*"))

    metrics_all = property(lambda self: self.key("metrics/*"))
    planner_log = property(lambda self: self.key(msgs.PlannerLog.KEY))
    operator_request = property(lambda self: self.key(msgs.OPERATOR_REQUEST_KEY))
    operator_reply = property(lambda self: self.key(msgs.OPERATOR_REPLY_KEY))

    def metrics(self, service: str) -> str:
        return self.key(f"metrics/{check_ns(service)}")

    def edf_tile(self, ix: int, iy: int, iz: int) -> str:
        return self.key(f"map/edf/{int(ix)}/{int(iy)}/{int(iz)}")

    def alive(self, service: str) -> str:
        return self.key(f"alive/{check_ns(service)}")

    def suffix(self, key: str) -> str:
        """``htp/<ns>/sim/state`` -> ``sim/state``; raises ValueError for another namespace."""
        p = self.prefix + "/"
        if not key.startswith(p):
            raise ValueError(f"key {key!r} is not under {p}")
        return key[len(p):]


# --------------------------------------------------------------------------------------
# Shutdown and helpers
# --------------------------------------------------------------------------------------
class Shutdown:
    """A stop flag set by SIGINT/SIGTERM (or :meth:`request`).  Handlers are installed only
    from the main thread; the previous handlers are restored by :meth:`restore`."""

    def __init__(self, install: bool = True):
        self._event = threading.Event()
        self.reason = ""
        self._previous: dict[int, object] = {}
        if install and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, _frame):
        self.request(signal.Signals(signum).name)

    def request(self, reason: str = "requested") -> None:
        if not self._event.is_set():
            self.reason = reason
            self._event.set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until shutdown is requested or ``timeout`` s pass; True if requested."""
        return self._event.wait(timeout)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def tune_for_latency(switch_interval_s: float = 0.001) -> None:
    """Shorten the interpreter's thread switch interval (default 5 ms) in a node process.

    A zenoh callback thread that must hand a message over waits for the GIL while another
    thread computes; with the default interval that wait alone can be 5 ms per hand-over
    (measured on the replan path: click -> reply).  1 ms costs a little throughput only."""
    import sys

    sys.setswitchinterval(switch_interval_s)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (for tests and ``htp fly``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int | None = None) -> str:
    return f"tcp/127.0.0.1:{free_port() if port is None else port}"


# --------------------------------------------------------------------------------------
# The bus: typed publish / subscribe / query with counting and never-die callbacks
# --------------------------------------------------------------------------------------
@dataclass
class Stats:
    """Per-key counters of one node: received, decode errors, handler errors, published."""

    received: Counter = field(default_factory=Counter)
    decode_errors: Counter = field(default_factory=Counter)
    handler_errors: Counter = field(default_factory=Counter)
    published: Counter = field(default_factory=Counter)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, counter: str, key: str, n: int = 1) -> None:
        with self.lock:
            getattr(self, counter)[key] += n

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self.lock:
            return {name: dict(getattr(self, name)) for name in
                    ("received", "decode_errors", "handler_errors", "published")}

    def summary(self) -> str:
        s = self.snapshot()
        parts = []
        for name, short in (("received", "rx"), ("published", "tx"), ("decode_errors", "bad"),
                            ("handler_errors", "err")):
            if s[name]:
                parts.append(f"{short} " + ", ".join(f"{k}={v}" for k, v in sorted(s[name].items())))
        return "; ".join(parts) or "idle"


class _RateLimitedLog:
    """Logs the first few occurrences of a problem per key, then one line every ``every`` s."""

    def __init__(self, logger: logging.Logger, first: int = 5, every: float = 10.0):
        self.logger, self.first, self.every = logger, first, every
        self._count: Counter = Counter()
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str, text: str, level=logging.WARNING) -> None:
        now = time.monotonic()
        with self._lock:
            self._count[key] += 1
            n = self._count[key]
            if n > self.first and now - self._last.get(key, 0.0) < self.every:
                return
            self._last[key] = now
        self.logger.log(level, "%s (occurrence %d)", text, n)


M = TypeVar("M", bound=msgs.Message)


class Publisher:
    """A typed publisher: ``send(msg)`` encodes (stamping the wall clock) and puts."""

    def __init__(self, bus: "Bus", key: str, label: str, *, reliable_block: bool = False, express: bool = False):
        import zenoh

        cc = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
        self._pub = bus.session.declare_publisher(key, congestion_control=cc, express=express)
        self._bus, self.key, self.label = bus, key, label

    def send(self, msg: msgs.Message, stamp_ns: int | None = None) -> int:
        """Publish ``msg``; returns the wire stamp (ns)."""
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self._pub.put(msgs.encode(msg, stamp_ns=stamp))
        self._bus.stats.add("published", self.label)
        return stamp

    def has_subscribers(self) -> bool:
        """Whether some subscriber matches this publisher now."""
        st = self._pub.matching_status
        return bool(getattr(st, "matching", st))

    def wait_for_subscribers(self, timeout: float = 5.0) -> bool:
        """Wait until a subscriber matches (True) or ``timeout`` s pass (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.has_subscribers():
                return True
            time.sleep(0.01)
        return self.has_subscribers()

    def undeclare(self):
        self._pub.undeclare()


class Bus:
    """One node's view of the bus: its session, namespace keys, counters and liveliness.

    Every callback registered through the bus is wrapped so that a malformed message is
    logged, counted and dropped, and an exception in the handler is logged and counted:
    a service never dies from a message.  Callbacks run on zenoh's threads and must be
    quick; heavy work goes to a worker thread (see the planner node).
    """

    def __init__(self, session, ns: str, service: str, *, limits: msgs.Limits = msgs.DEFAULT_LIMITS,
                 logger: logging.Logger | None = None):
        self.session = session
        self.keys = Keys(ns)
        self.service = service
        self.limits = limits
        self.stats = Stats()
        self.log = logger or logging.getLogger(f"htp.{service}")
        self._problem = _RateLimitedLog(self.log)
        self._entities: list = []
        self._token = None

    @classmethod
    def open(cls, tc: TransportConfig, service: str, **kwargs) -> "Bus":
        return cls(open_session(tc), tc.ns, service, **kwargs)

    # -- liveliness ------------------------------------------------------------------
    def declare_alive(self) -> None:
        """Declare the liveliness token ``htp/<ns>/alive/<service>``."""
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.service))

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        """Services whose liveliness token is present now."""
        found = set()
        for reply in self.session.liveliness().get(self.keys.alive_all, timeout=timeout):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return found

    # -- pub / sub -------------------------------------------------------------------
    def publisher(self, cls_or_key, *, label: str | None = None, reliable_block: bool = False,
                  express: bool = False) -> Publisher:
        key = cls_or_key if isinstance(cls_or_key, str) else self.keys.of(cls_or_key)
        label = label or (self.keys.suffix(key) if key.startswith(self.keys.prefix) else key)
        pub = Publisher(self, key, label, reliable_block=reliable_block, express=express)
        self._entities.append(pub)
        return pub

    def put(self, key: str, msg: msgs.Message, label: str | None = None) -> int:
        """Publish once on ``key`` without a declared publisher (EDF tiles, whose keys vary)."""
        stamp = time.time_ns()
        self.session.put(key, msgs.encode(msg, stamp_ns=stamp))
        self.stats.add("published", label or self.keys.suffix(key))
        return stamp

    def subscribe(self, cls: type[M], handler: Callable[[M, str, int], None], *, key: str | None = None,
                  label: str | None = None):
        """Subscribe to ``cls`` messages; ``handler(msg, key, receive_ns)`` runs on a zenoh thread."""
        key = key or self.keys.of(cls)
        label = label or cls.__name__

        def on_sample(sample):
            recv_ns = time.time_ns()
            self.stats.add("received", label)
            try:
                payload = sample.payload.to_bytes()
                msg = msgs.decode(cls, payload, self.limits)
            except msgs.DecodeError as exc:
                self.stats.add("decode_errors", label)
                self._problem(f"decode:{label}", f"dropped a bad {label} on {sample.key_expr}: {exc}")
                return
            self._call(label, handler, msg, str(sample.key_expr), recv_ns)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def subscribe_raw(self, key: str, handler: Callable[[str, bytes, int], None], label: str = "raw"):
        """Subscribe without decoding: ``handler(key, payload, receive_ns)`` (the recorder)."""

        def on_sample(sample):
            recv_ns = time.time_ns()
            self.stats.add("received", label)
            self._call(label, handler, str(sample.key_expr), sample.payload.to_bytes(), recv_ns)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def _call(self, label: str, handler, *args) -> None:
        try:
            handler(*args)
        except Exception as exc:  # a service never dies from a message
            self.stats.add("handler_errors", label)
            self._problem(f"handler:{label}", f"handler for {label} failed: {type(exc).__name__}: {exc}\n"
                          + traceback.format_exc(limit=6), level=logging.ERROR)

    # -- queries ---------------------------------------------------------------------
    def queryable(self, key: str, handler: Callable, *, label: str | None = None, complete: bool = False):
        """Serve ``key``: ``handler(query)`` runs on a zenoh thread; exceptions become
        ``reply_err({"error": "internal", ...})``."""
        label = label or self.keys.suffix(key)

        def on_query(query):
            self.stats.add("received", label)
            try:
                handler(query)
            except Exception as exc:
                self.stats.add("handler_errors", label)
                self._problem(f"query:{label}", f"query handler for {label} failed: {type(exc).__name__}: {exc}",
                              level=logging.ERROR)
                try:
                    query.reply_err(msgs.encode_map({"error": msgs.ErrorCode.INTERNAL.value,
                                                     "message": f"{type(exc).__name__}: {exc}"}))
                except Exception:
                    pass

        q = self.session.declare_queryable(key, on_query, complete=complete)
        self._entities.append(q)
        return q

    def reply_decode_error(self, query, err: msgs.DecodeError, label: str) -> None:
        self.stats.add("decode_errors", label)
        self._problem(f"decode:{label}", f"rejected a bad {label} query: {err}")
        query.reply_err(msgs.encode_map(err.to_reply()))

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0):
        """Blocking get: the list of replies (``zenoh.Reply``)."""
        return list(self.session.get(key, payload=payload, timeout=timeout))

    def get_async(self, key: str, on_reply: Callable, payload: bytes | None = None, timeout: float = 5.0,
                  on_done: Callable | None = None, label: str = "reply") -> None:
        """Non-blocking get: ``on_reply(reply, receive_ns)`` for each reply on a zenoh thread,
        then ``on_done()`` when the query is finalized."""
        import zenoh

        def cb(reply):
            self._call(label, on_reply, reply, time.time_ns())

        def drop():
            if on_done is not None:
                self._call(label, on_done)

        self.session.get(key, zenoh.handlers.Callback(cb, drop), payload=payload, timeout=timeout)

    # -- life cycle ------------------------------------------------------------------
    def start_stats_log(self, shutdown: Shutdown, period: float = 10.0) -> threading.Thread:
        """Log the counters every ``period`` s until shutdown."""

        def loop():
            while not shutdown.wait(period):
                self.log.info("stats: %s", self.stats.summary())

        th = threading.Thread(target=loop, name=f"{self.service}-stats", daemon=True)
        th.start()
        return th

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities.clear()
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_for_services(session, ns: str, services, timeout: float, poll: float = 0.2,
                      stop: Shutdown | None = None) -> set[str]:
    """Poll liveliness until every service in ``services`` has a token; returns the missing
    ones (empty when all came up within ``timeout`` s)."""
    want = set(services)
    keys = Keys(ns)
    deadline = time.monotonic() + timeout
    missing = set(want)
    while time.monotonic() < deadline and not (stop and stop.requested):
        found = set()
        for reply in session.liveliness().get(keys.alive_all, timeout=min(1.0, max(0.1, poll * 2))):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        missing = want - found
        if not missing:
            return set()
        time.sleep(poll)
    return missing


class MetricsReporter:
    """Collects a node's latency samples (ms) and counters and publishes them as
    :class:`common.messages.Metrics` on ``htp/<ns>/metrics/<service>`` every ``period`` s and
    on :meth:`flush` (call it at shutdown).  Thread-safe."""

    def __init__(self, bus: Bus, period: float = 1.0):
        self.bus = bus
        self.period = period
        self._pub = bus.publisher(bus.keys.metrics(bus.service), label="metrics", reliable_block=True)
        self._lock = threading.Lock()
        self._latency: dict[str, list[float]] = {}
        self._applied: list[tuple[int, float]] = []
        self.counters: Counter = Counter()
        self.t = 0.0            # latest sim time the node knows (s)
        self._seq = 0
        self._thread: threading.Thread | None = None

    def latency(self, name: str, ms: float) -> None:
        if ms == ms and abs(ms) != float("inf"):
            with self._lock:
                self._latency.setdefault(name, []).append(float(ms))

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def applied(self, trajectory_seq: int, t: float) -> None:
        with self._lock:
            self._applied.append((int(trajectory_seq), float(t)))

    def flush(self) -> None:
        with self._lock:
            lat, self._latency = self._latency, {}
            applied, self._applied = self._applied, []
            counters = dict(self.counters)
            seq = self._seq
            self._seq += 1
        # What the bus rejected, per stream label, so that status and reports show it too
        # ("rejected/<label>": bad payloads dropped or answered with reply_err).
        bus_stats = self.bus.stats.snapshot()
        for label, n in bus_stats["decode_errors"].items():
            counters[f"rejected/{label}"] = n
        for label, n in bus_stats["handler_errors"].items():
            counters[f"handler_errors/{label}"] = n
        # ... and what it published, per stream, so a recording can be checked for losses
        for label, n in bus_stats["published"].items():
            counters[f"published/{label}"] = n
        msg = msgs.Metrics(t=max(0.0, float(self.t)), seq=seq, service=self.bus.service, latency_ms=lat,
                           counters=counters, applied=tuple(applied))
        try:
            self._pub.send(msg)
        except Exception as exc:  # the session may be closing
            log.debug("metrics flush failed: %s", exc)

    def start(self, shutdown: Shutdown) -> None:
        def loop():
            while not shutdown.wait(self.period):
                self.flush()

        self._thread = threading.Thread(target=loop, name=f"{self.bus.service}-metrics", daemon=True)
        self._thread.start()
