"""Recorded sessions: MCAP files of bus messages (write, read, decode).

One MCAP channel per key expression (``htp/<ns>/sim/state``, ...), message encoding
``msgpack`` (self-describing, so channels carry no schema, schema id 0), chunks compressed
with zstd.  Each message's ``log_time`` is its receive time at the recorder (wall clock,
ns) and ``publish_time`` the sender's ``stamp_ns`` when the payload has one.  A metadata
record named ``htp`` holds the namespace and whatever the recorder was told (scenario,
mode, pilot, ...).  Standard tools (``mcap info``, Foxglove) can index and inspect the file.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from common import messages as msgs

MESSAGE_ENCODING = "msgpack"
METADATA_NAME = "htp"


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded sample: its key, raw msgpack payload, receive time (ns, wall clock at the
    recorder) and publish time (ns, sender's stamp, or the receive time if it had none)."""

    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int

    def suffix(self) -> str:
        """The key after ``htp/<ns>/``."""
        parts = self.key.split("/", 2)
        return parts[2] if len(parts) == 3 and parts[0] == "htp" else self.key

    def decode(self, limits: msgs.Limits = msgs.DEFAULT_LIMITS):
        """The typed message (common.messages) or None for a key with no known type.
        Raises DecodeError on a bad payload."""
        cls = msgs.type_for_key(self.suffix())
        return None if cls is None else msgs.decode(cls, self.payload, limits)


def _stamp_of(payload: bytes) -> int | None:
    """The ``stamp_ns`` of a msgpack map, cheaply (None when absent or not a map)."""
    try:
        d = msgs.unpack(payload)
    except msgs.DecodeError:
        return None
    s = d.get("stamp_ns")
    return s if isinstance(s, int) and not isinstance(s, bool) and s >= 0 else None


class SessionWriter:
    """Writes bus messages into an MCAP file.  Thread-safe: zenoh callbacks may call
    :meth:`write` concurrently.  Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="htp")
        if metadata:
            self._writer.add_metadata(METADATA_NAME, {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0
        self._closed = False

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if publish_time_ns is None:
            publish_time_ns = _stamp_of(payload) or log_time_ns
        with self._lock:
            if self._closed:
                return
            ch = self._channels.get(key)
            if ch is None:
                ch = self._writer.register_channel(topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0)
                self._channels[key] = ch
                self._seq[key] = 0
            self._writer.add_message(ch, log_time=int(log_time_ns), data=bytes(payload),
                                     publish_time=int(publish_time_ns), sequence=self._seq[key])
            self._seq[key] += 1
            self.count += 1

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_session(path: str | Path, topics_suffix: tuple[str, ...] | None = None) -> Iterator[RecordedMessage]:
    """The recorded messages in receive-time order; ``topics_suffix`` keeps only keys
    ending in one of these suffixes (``("operator/click",)``)."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if topics_suffix and not channel.topic.endswith(topics_suffix):
                continue
            yield RecordedMessage(channel.topic, bytes(message.data), int(message.log_time), int(message.publish_time))


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``htp`` metadata record of a session file ({} if absent)."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as f:
        for meta in make_reader(f).iter_metadata():
            if meta.name == METADATA_NAME:
                return dict(meta.metadata)
    return {}
