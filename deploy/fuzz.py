"""Fuzz a running HTP system: malformed messages to every subscriber and queryable.

``python -m deploy.fuzz --connect tcp/127.0.0.1:7447 --ns uav0 --count 10000`` connects to a
running deployment and sends ``count`` malformed payloads, round robin over every stream
key of the contract and the ``planner/replan`` queryable: random bytes, msgpack that is not
a map, truncated payloads, missing required keys, wrong types, NaN/inf, huge or lying
arrays, oversize payloads, out-of-range values (clicks outside [0, 1], points outside the
world) and unknown enum values (modes, sources, kinds).

Every payload is checked locally to be *rejected* by :func:`common.messages.decode` before
it is sent — the fuzzer never sends a well-formed message, so it cannot steer the vehicle or
corrupt the map, only test that receivers reject garbage.  (A mutation that happens to stay
valid is dropped and another one drawn.)  Every query must come back with ``reply_err``
``{"error", "message"}`` and no ok reply; :class:`FuzzResult` counts what came back.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np

from common import messages as m
from common.bspline import UniformBSpline

log = logging.getLogger("htp.fuzz")

# key suffix after htp/<ns>/ -> message class (EDF tiles get random tile indices)
STREAM_TARGETS: tuple[tuple[str, type[m.Message]], ...] = (
    ("sim/state", m.State),
    ("sim/depth", m.DepthCloud),
    ("sim/fpv", m.FpvFrame),
    ("sim/event", m.Event),
    ("map/edf", m.EdfTile),
    ("operator/click", m.Click),
    ("operator/guidance", m.Guidance),
    ("planner/trajectory", m.TrajectoryMsg),
    ("planner/log", m.PlannerLog),
    ("metrics/sim", m.Metrics),
)
QUERY_TARGETS: tuple[tuple[str, type[m.Message]], ...] = (("planner/replan", m.ReplanRequest),)


def examples(seed: int = 0) -> dict[type[m.Message], m.Message]:
    """One small valid message of every fuzzed type (the seeds that get mutated)."""
    rng = np.random.default_rng(seed)
    pose = m.PoseMsg(np.array([2.0, 2.0, 1.5]), np.array([1.0, 0.0, 0.0, 0.0]))
    spline = UniformBSpline(t0=0.0, dt=0.5, ctrl=rng.uniform(1.0, 3.0, size=(8, 3)), degree=5)
    return {
        m.State: m.State(t=1.0, p=np.array([2.0, 2.0, 1.5]), v=np.zeros(3), a=np.zeros(3),
                         q=np.array([1.0, 0.0, 0.0, 0.0]), w=np.zeros(3), seq=1),
        m.DepthCloud: m.DepthCloud(t=1.0, seq=1, pose=pose, points=rng.uniform(1, 3, (16, 3)).astype(np.float32),
                                   range_max=2.5),
        m.FpvFrame: m.FpvFrame(t=1.0, seq=1, width=4, height=3, K=(4.0, 4.0, 2.0, 1.5), pose=pose, format="rgb8",
                               image=bytes(4 * 3 * 3)),
        m.Event: m.Event(t=1.0, kind=m.EventKind.GATE_PASSED, gate=0, seq=1),
        m.EdfTile: m.EdfTile(t=1.0, index=(0, 0, 0), version=1, resolution=0.05, tile_size=4,
                             origin=(0.0, 0.0, 0.0), d_max=1.0, codes=np.full((4, 4, 4), 65535, np.uint16)),
        m.Click: m.Click(t=1.0, seq=1, u=0.5, v=0.5, source=m.ClickSource.SYNTHETIC),
        m.Guidance: m.Guidance(t=1.0, seq=1, p=np.array([2.0, 2.0, 1.5]), click_seq=1),
        m.TrajectoryMsg: m.TrajectoryMsg(t=1.0, seq=1, trajectory=spline),
        m.ReplanRequest: m.ReplanRequest(seq=1, mode=m.ReplanMode.HTP, guidance=np.array([2.0, 2.0, 1.5])),
        m.PlannerLog: m.PlannerLog(t=1.0, seq=1, reason="guidance", status="ok", request_seq=1, opt_ms=2.0,
                                   guidance=np.array([2.0, 2.0, 1.5])),
        m.Metrics: m.Metrics(t=1.0, seq=1, service="sim", latency_ms={"replan_to_applied": [1.0, 2.0]},
                             counters={"trajectories_applied": 1}),
    }


# Values of the wrong type for any field, and non-finite / out-of-range numbers.
_WRONG_TYPES = ("x", "", [], [1, 2], {}, {"dtype": "<f4"}, None, True, b"\x00\x01", 2**64 - 1, -(2**63), 1.5e308)
_NON_FINITE = (math.nan, math.inf, -math.inf)
_UNKNOWN_ENUMS = {"mode": "turbo", "source": "hacker", "kind": "explode", "format": "gif", "reason": "because",
                  "encoding": "zstd", "dtype": "<c16"}
_OUT_OF_RANGE = {"u": (-0.1, 1.5, 1e300), "v": (-1.0, 2.0), "t": (-1.0, 1e12), "seq": (-1,), "stamp_ns": (-5,),
                 "range_max": (0.0, -2.5), "width": (0, 10**6), "height": (0, -3), "tile_size": (0, 10**4),
                 "resolution": (0.0, -1.0), "d_max": (0.0,), "gate": (-1,), "click_seq": (-7,), "dt": (0.0, -1.0),
                 "degree": (-1, 99), "version": (-1,)}
_FAR = [1.0e7, -1.0e7, 5.0]  # a point far outside any world box


@dataclass
class Payload:
    kind: str    # the mutation (random_bytes, missing_key:p, nan:t, ...)
    data: bytes


class PayloadFactory:
    """Draws malformed payloads for a message class; each is checked to be rejected."""

    KINDS = ("random_bytes", "not_a_map", "truncated", "missing_key", "wrong_type", "non_finite",
             "out_of_range", "unknown_enum", "huge_array", "oversize", "far_point", "deep_nesting")

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.examples = examples(seed)
        self.kept: Counter = Counter()
        self.redrawn: Counter = Counter()

    def _wire(self, cls) -> dict:
        return msgpack.unpackb(m.encode(self.examples[cls]), raw=False)

    def _pick(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    def _paths(self, obj, prefix=()):
        """Every (path, value) in a nested wire map, lists included."""
        if isinstance(obj, dict):
            for k, v in obj.items():
                yield prefix + (k,), v
                yield from self._paths(v, prefix + (k,))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                yield prefix + (i,), v
                yield from self._paths(v, prefix + (i,))

    @staticmethod
    def _set(obj, path, value):
        for p in path[:-1]:
            obj = obj[p]
        obj[path[-1]] = value

    @staticmethod
    def _delete(obj, path):
        for p in path[:-1]:
            obj = obj[p]
        del obj[path[-1]]

    def _mutate(self, cls, kind: str) -> tuple[str, bytes]:
        rng = self.rng
        wire = self._wire(cls)
        pack = lambda o: msgpack.packb(o, use_bin_type=True)  # noqa: E731
        if kind == "random_bytes":
            return kind, rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        if kind == "not_a_map":
            return kind, pack(self._pick([[1, 2, 3], 42, "state", None, 1.5, b"raw", [{"t": 1.0}]]))
        if kind == "truncated":
            data = pack(wire)
            return kind, data[: int(rng.integers(0, max(1, len(data) - 1)))]
        paths = list(self._paths(wire))
        if kind == "missing_key":
            key = self._pick(list(wire))
            del wire[key]
            return f"{kind}:{key}", pack(wire)
        if kind == "wrong_type":
            path = paths[int(rng.integers(len(paths)))][0]
            self._set(wire, path, self._pick(_WRONG_TYPES))
            return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
        if kind == "non_finite":
            numeric = [p for p, v in paths if isinstance(v, float)]
            if not numeric:
                return self._mutate(cls, "wrong_type")
            path = numeric[int(rng.integers(len(numeric)))]
            self._set(wire, path, self._pick(_NON_FINITE))
            return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
        if kind == "out_of_range":
            ranged = [p for p, _ in paths if isinstance(p[-1], str) and p[-1] in _OUT_OF_RANGE]
            if not ranged:
                return self._mutate(cls, "far_point")
            path = ranged[int(rng.integers(len(ranged)))]
            self._set(wire, path, self._pick(_OUT_OF_RANGE[path[-1]]))
            return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
        if kind == "unknown_enum":
            enums = [p for p, _ in paths if isinstance(p[-1], str) and p[-1] in _UNKNOWN_ENUMS]
            if not enums:
                return self._mutate(cls, "wrong_type")
            path = enums[int(rng.integers(len(enums)))]
            self._set(wire, path, _UNKNOWN_ENUMS[path[-1]])
            return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
        if kind == "huge_array":
            arrays = [p for p, v in paths if isinstance(v, dict) and "shape" in v]
            if arrays:
                path = arrays[int(rng.integers(len(arrays)))]
                arr = dict(self._get(wire, path))
                arr["shape"] = self._pick([[10**9, 3], [2**31, 2**31, 2**31], [-1, 3], [3], []])
                self._set(wire, path, arr)
                return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
            vectors = [p for p, v in paths if isinstance(v, list) and v]
            if vectors:
                path = vectors[int(rng.integers(len(vectors)))]
                self._set(wire, path, [0.0] * int(rng.integers(5, 50_000)))
                return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
            return self._mutate(cls, "wrong_type")
        if kind == "oversize":
            # Only where the limit is small: megabytes of padding would test the network, not the receiver.
            if cls.MAX_BYTES > 64 * 1024:
                return self._mutate(cls, "huge_array")  # never comes back here: it ends in wrong_type
            wire["padding"] = bytes(int(cls.MAX_BYTES) + 1)
            return kind, pack(wire)
        if kind == "far_point":
            vecs = [p for p, v in paths if isinstance(v, list) and len(v) == 3 and isinstance(p[-1], str)
                    and p[-1] in ("p", "guidance")]
            if not vecs:
                return self._mutate(cls, "non_finite")
            path = vecs[int(rng.integers(len(vecs)))]
            self._set(wire, path, list(_FAR))
            return f"{kind}:{'.'.join(map(str, path))}", pack(wire)
        if kind == "deep_nesting":
            # msgpack's packer refuses deep nesting, so write the bytes: a one-key map whose
            # value is a list of a list of ... (0x91 = array of one element), 100-5000 deep.
            key = self._pick(list(wire))
            depth = int(rng.integers(100, 5000))
            return f"{kind}:{key}", b"\x81" + pack(key) + b"\x91" * depth + pack(1.0)
        raise ValueError(f"unknown mutation kind {kind!r}; known: {self.KINDS}")

    @staticmethod
    def _get(obj, path):
        for p in path:
            obj = obj[p]
        return obj

    def draw(self, cls: type[m.Message], max_tries: int = 50) -> Payload:
        """One payload that :func:`common.messages.decode` rejects for ``cls``.  Raises
        RuntimeError when the decoder fails with anything but DecodeError (a validation bug)."""
        for _ in range(max_tries):
            kind, data = self._mutate(cls, self._pick(self.KINDS))
            try:
                m.decode(cls, data)
            except m.DecodeError:
                self.kept[kind.split(":")[0]] += 1
                return Payload(kind, data)
            except Exception as exc:  # the contract: decode raises DecodeError only
                raise RuntimeError(f"decode({cls.__name__}) raised {type(exc).__name__} on {kind}: {exc}") from exc
            self.redrawn[kind.split(":")[0]] += 1  # still valid: never send it
        raise RuntimeError(f"could not draw a rejected {cls.__name__} payload in {max_tries} tries")


@dataclass
class FuzzResult:
    """What one fuzz run sent and what came back (queries)."""

    sent: Counter = field(default_factory=Counter)          # per key suffix
    kinds: Counter = field(default_factory=Counter)         # per mutation kind
    queries: int = 0
    err_replies: int = 0                                    # queries answered with reply_err
    ok_replies: int = 0                                     # must stay 0: garbage was accepted
    unanswered: int = 0                                     # queries that finished with no reply
    error_codes: Counter = field(default_factory=Counter)   # "error" field of the err replies
    bad_err_payloads: int = 0                               # err replies not {"error", "message"}

    @property
    def total(self) -> int:
        return sum(self.sent.values())

    def table(self) -> str:
        rows = [f"{'key':22s} {'sent':>7s}"] + [f"{k:22s} {v:7d}" for k, v in sorted(self.sent.items())]
        rows.append(f"queries {self.queries}: reply_err {self.err_replies}, ok {self.ok_replies}, "
                    f"unanswered {self.unanswered}; codes {dict(self.error_codes)}")
        return "\n".join(rows)


def run_fuzz(session, ns: str, count: int, seed: int = 0, rate_hz: float = 2000.0, query_every: int = 10,
             query_timeout: float = 5.0, block: bool = False, stop: threading.Event | None = None) -> FuzzResult:
    """Send ``count`` malformed payloads through ``session`` (an open zenoh session) to the
    keys of namespace ``ns``: one query on ``planner/replan`` every ``query_every`` messages,
    puts round robin on the stream keys otherwise, at most ``rate_hz`` per second.  ``block``:
    puts use congestion control BLOCK (none dropped on the way, for exact counts) instead of
    DROP.  Waits for the outstanding queries to finish (``query_timeout`` s each)."""
    import zenoh

    congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP

    if count < 0 or rate_hz <= 0 or query_every < 1:
        raise ValueError("count must be >= 0, rate_hz > 0 and query_every >= 1")
    factory = PayloadFactory(seed)
    result = FuzzResult()
    lock = threading.Lock()
    pending = threading.Semaphore(64)  # bound the queries in flight
    outstanding: list[threading.Event] = []
    root = f"htp/{ns}"

    def on_reply(state, reply):
        with lock:
            state["replies"] += 1
            if reply.ok is not None:
                result.ok_replies += 1
                return
            result.err_replies += 1
            try:
                body = msgpack.unpackb(reply.err.payload.to_bytes(), raw=False)
                if not (isinstance(body, dict) and isinstance(body.get("error"), str)
                        and isinstance(body.get("message"), str)):
                    raise ValueError("not an error map")
                result.error_codes[body["error"]] += 1
            except Exception:
                result.bad_err_payloads += 1

    def query(payload: Payload, suffix: str):
        state = {"replies": 0}
        done = threading.Event()
        outstanding.append(done)

        def finished():
            with lock:
                if state["replies"] == 0:
                    result.unanswered += 1
            pending.release()
            done.set()

        pending.acquire()
        session.get(f"{root}/{suffix}", zenoh.handlers.Callback(lambda r: on_reply(state, r), finished),
                    payload=payload.data, timeout=query_timeout)

    period = 1.0 / rate_hz
    next_t = time.monotonic()
    stream_i = 0
    for i in range(count):
        if stop is not None and stop.is_set():
            break
        if i % query_every == query_every - 1:
            suffix, cls = QUERY_TARGETS[(i // query_every) % len(QUERY_TARGETS)]
            payload = factory.draw(cls)
            query(payload, suffix)
            result.queries += 1
        else:
            suffix, cls = STREAM_TARGETS[stream_i % len(STREAM_TARGETS)]
            stream_i += 1
            payload = factory.draw(cls)
            key = suffix
            if cls is m.EdfTile:
                ix, iy, iz = factory.rng.integers(-5, 50, 3)
                key = f"{suffix}/{ix}/{iy}/{iz}"
            session.put(f"{root}/{key}", payload.data, congestion_control=congestion)
        result.sent[suffix] += 1
        result.kinds[payload.kind.split(":")[0]] += 1
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    for done in outstanding:
        done.wait(query_timeout + 5.0)
    return result


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--config", default=None, help="zenoh JSON5 config (e.g. a bundle from `htp certs`)")
    p.add_argument("--ns", default="uav0", help="namespace of the running system (default uav0)")
    p.add_argument("--count", type=int, default=10_000, help="malformed messages to send (default 10000)")
    p.add_argument("--rate", type=float, default=2000.0, help="messages per second at most")
    p.add_argument("--seed", type=int, default=0, help="seed of the generator (default 0)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.fuzz", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args) -> int:
    import json

    import zenoh

    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    if args.connect or not args.config:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect or ["tcp/127.0.0.1:7447"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        result = run_fuzz(session, args.ns, args.count, seed=args.seed, rate_hz=args.rate)
    print(result.table())
    return 0 if result.ok_replies == 0 and result.unanswered == 0 and result.bad_err_payloads == 0 else 1


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
