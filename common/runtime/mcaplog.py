"""MCAP logs: one file per process, JSON messages on JSON-schema channels.

Each station writes one MCAP file (:class:`McapLog`) that Foxglove opens as is:
every topic is a channel with ``message_encoding="json"`` and a ``jsonschema``
schema ``{"type": "object", "properties": {...}}`` built from the field types given
to :meth:`McapLog.add_topic`.

Crash safety:
    Messages are grouped in chunks. A chunk is finished, and the file object flushed
    to the operating system (``write(2)``, no ``fsync``), whenever its uncompressed
    size exceeds ``chunk_size`` or ``flush_interval_s`` of wall time has passed since
    the last finished chunk. Finished chunks are therefore already in the file when the
    process is killed (even with SIGKILL): :func:`read_messages` reads such a
    truncated file up to its last complete chunk and stops there cleanly. The time
    check runs inside :meth:`McapLog.write`, so the loss window is
    ``flush_interval_s`` plus the gap between two writes; a process that stops
    writing for a long time should call :meth:`McapLog.flush`.

Determinism:
    Nothing in the file depends on the wall clock unless the caller writes it (the
    mcap writer stores only the log/publish times it is given, and zstd output
    depends only on its input), so the same sequence of calls gives a byte-identical
    file **provided chunk boundaries do not depend on time**: lockstep runs that
    compare logs by bytes must pass ``flush_interval_s=None`` (size-only chunking).

Background writing (``background=True``, the station processes in real time):
    :meth:`McapLog.write` checks and encodes the message on the caller's thread and
    appends the bytes to a bounded queue; a writer thread adds them to the chunk and
    finishes, compresses (zstd runs outside the GIL) and writes the chunks, so the
    control loop never waits for a chunk. The writer thread makes exactly the calls
    the caller would have made, in the same order, so the file is the same byte for
    byte (lockstep). It drains the queue every :data:`WRITER_POLL_S` and works in
    small batches (yielding the GIL between them); a full queue
    (``queue_limit`` messages) makes :meth:`McapLog.write` wait for it (counted in
    :attr:`McapLog.queue_waits`, nothing is dropped). Crash safety: a SIGKILL also loses
    the messages still queued (at most a poll interval's worth at a normal rate).
    Every other call (topics, metadata, flush, close) first waits for the queue to
    drain. An error of the writer thread (e.g. a full disk) is raised by the next call.

Writer process (``background="process"``, the station processes in real time):
    the caller checks, encodes and queues as above; the queued bytes go in batches
    through a pipe to a child process (:mod:`teleop.common.runtime.mcapsink`), which
    makes the same calls on an in-line log (the same file, byte for byte) and so
    finishes, compresses and writes the chunks outside this process and its GIL. The
    real-time loop hands the queue over itself, in its slack after each step
    (:meth:`McapLog.pump`); a sender thread does it every :data:`SENDER_POLL_S`
    otherwise. Measured (``benchmarks/bench_arm.py --log-writers``, 1 kHz arm
    stations, native kernel, ``SCHED_FIFO``, load 2-3): deadline misses 1.15-1.41 %
    with the writer thread, 0.10-0.32 % with the writer process; with the file work
    dropped altogether (an experiment) 0.01 %. A killed station leaves the file up
    to the last message handed over, not closed in order.

Non-finite floats:
    JSON has no NaN or infinity; such values are written as ``null`` (a strict JSON
    parser, as Foxglove's, then still reads the message). :func:`read_messages`
    returns them as ``None`` and :func:`read_topic_arrays` as ``nan``. A field that
    some records leave undefined is declared ``"number_or_null"`` so that its records
    still validate against the channel's schema; a ``"number"`` field must be finite.

Schemas:
    ``{"type": "object", "properties": ..., "required": [every field],
    "additionalProperties": false}``: every record carries exactly its fields.

Messages are read back in the order they were written (which is log-time order when
the caller writes in time order).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from mcap.exceptions import InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer
from teleop.common.errors import TeleopError

if TYPE_CHECKING:
    from teleop.common.runtime.mcapsink import WriterProcess

__all__ = [
    "FIELD_TYPES",
    "LoggedMessage",
    "McapLog",
    "McapLogError",
    "UnknownTopicError",
    "is_complete",
    "read_arrays",
    "read_messages",
    "read_metadata",
    "read_topic_arrays",
]

#: Field type names accepted by :meth:`McapLog.add_topic` -> JSON-schema fragment.
FIELD_TYPES: dict[str, dict[str, Any]] = {
    "number": {"type": "number"},
    # a number that some records leave undefined (written as null, e.g. the delays of a
    # packet that was never delivered): JSON has no NaN, and null is what it reads as
    "number_or_null": {"type": ["number", "null"]},
    "integer": {"type": "integer"},
    "string": {"type": "string"},
    "boolean": {"type": "boolean"},
    "array": {"type": "array", "items": {"type": "number"}},
}

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

_MAGIC = b"\x89MCAP0\r\n"
#: Bytes of a Message record besides its data: opcode 1 + length 8 + channel id 2
#: + sequence 4 + log time 8 + publish time 8.
_MESSAGE_OVERHEAD = 31
#: Footer record (opcode 1 + length 8 + 3 fields of 8, 8, 4 bytes) then the magic.
_FOOTER_TAIL = 1 + 8 + 20 + len(_MAGIC)
#: Column name that :func:`read_topic_arrays` adds; a field may not use it.
_LOG_TIME = "log_time"


class McapLogError(TeleopError, ValueError):
    """An MCAP log could not be written or read as asked.

    Attributes:
        path: the file concerned (``""`` if not applicable).
    """

    def __init__(self, path: str | os.PathLike[str], message: str) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class UnknownTopicError(McapLogError, KeyError):
    """A topic that was never added (writer) or is absent from the file (reader).

    Attributes:
        topic: the unknown topic.
        known: the topics that do exist.
    """

    def __init__(self, path: str | os.PathLike[str], topic: str, known: Iterable[str]) -> None:
        self.topic = topic
        self.known = tuple(known)
        super().__init__(path, f"unknown topic {topic!r}; known topics: {list(self.known)}")

    __str__ = Exception.__str__  # KeyError would repr-quote the message


class LoggedMessage(NamedTuple):
    """One message read back from a log.

    Attributes:
        topic: channel topic (``"/master/state"``).
        log_time_ns: log time [ns].
        publish_time_ns: publish time [ns].
        data: the decoded JSON payload (arrays as lists, non-finite floats as None).
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: dict[str, Any]


def _to_json(value: Any) -> Any:
    """``default`` hook of the encoder: numpy arrays and scalars to Python values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot log a value of type {type(value).__name__}: {value!r}")


def _finite(value: Any) -> Any:
    """Copy of a payload value with non-finite floats replaced by None (slow path)."""
    if isinstance(value, (np.ndarray, np.generic)):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    return value


# Built once: json.dumps with non-default options builds a new encoder per call.
_ENCODER = json.JSONEncoder(
    separators=(",", ":"), allow_nan=False, check_circular=False, default=_to_json
)
_encode = _ENCODER.encode

try:  # orjson formats floats about 10x faster; it writes NaN/inf as null like _finite
    import orjson

    _ORJSON_OPTS = orjson.OPT_SERIALIZE_NUMPY
    _orjson_dumps = orjson.dumps
except ImportError:  # pragma: no cover - orjson is a dependency; keep a pure fallback
    _orjson_dumps = None


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log and publish time


class _MessageIndex(MessageIndex):
    """mcap's MessageIndex record, written with two ``struct`` calls instead of two per
    entry (the same bytes): a chunk's index no longer holds the GIL for a millisecond."""

    def write(self, stream: Any) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack("<HI", self.channel_id, len(recs) * 16))
        if recs:
            stream.write(struct.pack(f"<{2 * len(recs)}Q", *itertools.chain.from_iterable(recs)))
        stream.finish_record()


class _MessageAppender:
    """What ``mcap.writer.Writer.add_message`` does for a chunked writer whose chunks
    only we finish, in one ``struct`` call and one buffer write per message.

    The same statistics, the same message index entries and the same record bytes as
    the mcap writer (so the file is byte-identical; ``tests/test_lockstep_golden.py`` checks
    it), without its per-message ``Message`` dataclass and five small writes. It
    reaches into the writer's private state, so it is used only when that state has
    the expected shape; otherwise :meth:`McapLog.write` calls the public
    ``add_message``.
    """

    __slots__ = ("_builder", "_stats")

    def __init__(self, writer: Writer) -> None:
        self._stats = writer._Writer__statistics  # type: ignore[attr-defined]
        self._builder = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        b, st = self._builder, self._stats
        for obj, names in ((st, ("message_count", "message_start_time", "message_end_time",
                                 "channel_message_counts")),
                           (b, ("message_indices", "message_start_time", "message_end_time", "num_messages",
                                "record_writer"))):
            if not all(hasattr(obj, n) for n in names):
                raise AttributeError(f"unexpected mcap writer internals: {type(obj).__name__}")
        if not hasattr(b.record_writer, "_buffer"):
            raise AttributeError("unexpected mcap RecordBuilder")

    @classmethod
    def for_writer(cls, writer: Writer) -> _MessageAppender | None:
        try:
            return cls(writer)
        except AttributeError:
            return None

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        b = self._builder
        if b.num_messages == 0:
            b.message_start_time = log_time
        elif log_time < b.message_start_time:
            b.message_start_time = log_time
        if log_time > b.message_end_time:
            b.message_end_time = log_time
        index = b.message_indices.get(channel_id)
        if not index:
            index = b.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        buf = b.record_writer._buffer  # a new BytesIO after each finished chunk
        index.records.append((log_time, buf.tell()))
        b.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time,
                                     publish_time))
        buf.write(data)


#: how often the background writer looks for queued messages [s]
WRITER_POLL_S = 0.002
#: how often the writer process's sender thread looks for queued messages [s]: a
#: real-time loop hands them over itself after each step (:meth:`McapLog.pump`), so the
#: thread wakes (and takes the GIL) rarely
SENDER_POLL_S = 0.02
#: messages the background writer adds before it yields the GIL to the control loop
_WRITER_BATCH = 16
#: most messages the sender hands to the writer process in one batch (one msgpack call
#: holds the GIL: about 0.3 us a message)
_SENDER_BATCH = 128


class _WriterProcessFailed(Exception):
    """The writer process stopped (its own error, or it died)."""


class _Topic:
    """Writer-side state of one channel."""

    __slots__ = ("channel_id", "fields", "properties", "sequence")

    def __init__(self, channel_id: int, properties: dict[str, str]) -> None:
        self.channel_id = channel_id
        self.properties = properties
        self.fields = frozenset(properties)
        self.sequence = 0


class McapLog:
    """One MCAP file per process.

    Not thread-safe: write from one thread (the station's loop); with
    ``background=True`` a writer thread of the log's own does the file work.

    Args:
        path: file to create (truncated if it exists).
        metadata: metadata records written at the start, name -> {key: value}.
        chunk_size: a chunk is finished once its uncompressed size exceeds this [bytes].
        flush_interval_s: a chunk is also finished when this much wall time [s] has
            passed since the last finished chunk; ``None`` disables it (size-only
            chunking, required for byte-identical lockstep logs).
        profile: MCAP header profile.
        compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
        background: ``True`` or ``"thread"``: finish and write chunks on a writer thread;
            ``"process"``: in a writer process (:mod:`teleop.common.runtime.mcapsink`);
            ``False``: in line (module docstring).
        queue_limit: with ``background``: most messages queued before :meth:`write`
            waits for the writer.

    Raises:
        McapLogError: a bad argument, or a metadata value that is not a string.
        OSError: the file cannot be created.

    Example:
        >>> with McapLog(out / "slave.mcap", metadata={"station": {"role": "slave"}}) as log:
        ...     log.add_topic("/slave/state", {"t": "number", "x_s": "array"})
        ...     log.write("/slave/state", 0, {"t": 0.0, "x_s": np.zeros(3)})
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] = {},
        chunk_size: int = 32 * 1024,
        flush_interval_s: float | None = 0.5,
        profile: str = "teleop",
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        background: bool | Literal["thread", "process"] = False,
        queue_limit: int = 50_000,
    ) -> None:
        self._path = Path(path)
        mode = ("thread" if background else "inline") if isinstance(background, bool) else background
        if mode not in ("inline", "thread", "process"):
            raise McapLogError(path, f"background must be False, True, 'thread' or 'process', got {background!r}")
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise McapLogError(path, f"chunk_size must be a positive int [bytes], got {chunk_size!r}")
        if flush_interval_s is not None and not (
            isinstance(flush_interval_s, (int, float)) and flush_interval_s > 0
        ):
            raise McapLogError(
                path, f"flush_interval_s must be > 0 [s] or None, got {flush_interval_s!r}"
            )
        if compression not in _COMPRESSION:
            raise McapLogError(
                path, f"unknown compression {compression!r}; known: {sorted(_COMPRESSION)}"
            )
        if not hasattr(Writer, "flush"):  # the public way to end a chunk (mcap 1.6 has it)
            raise McapLogError(path, "the installed mcap lacks Writer.flush(); need mcap>=1.6")
        self._chunk_size = chunk_size
        self._flush_interval_s = None if flush_interval_s is None else float(flush_interval_s)
        self._compression = compression
        self._profile = profile
        self._topics: dict[str, _Topic] = {}
        self._pending = 0  # uncompressed bytes in the open chunk (our own count)
        self._closed = False
        #: background="process": the writer process that owns the file (module mcapsink)
        self._proc: WriterProcess | None = None
        if mode == "process":
            self._start_writer_process(chunk_size, flush_interval_s, profile, compression)
        else:
            self._open_file(compression, profile)
        self._last_chunk = time.monotonic()
        self._queue: deque[tuple[int, int, bytes, int, int]] | None = None
        self._queue_limit = max(1, int(queue_limit))
        self._lock = threading.Lock()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None  # raised once by the caller's next call
        self._failed: BaseException | None = None  # kept: close() then writes no summary
        #: times :meth:`write` waited for a full queue (background writing)
        self.queue_waits = 0
        #: most messages queued at once (background writing)
        self.queue_peak = 0
        try:
            for name, data in metadata.items():
                self.add_metadata(name, data)
        except BaseException:
            self.close()
            raise
        if mode != "inline":
            self._queue = deque()
            self._thread = threading.Thread(target=self._writer_loop, name=f"mcap-writer {self._path.name}",
                                            daemon=True)
            self._thread.start()

    def _open_file(self, compression: str, profile: str) -> None:
        self._file: IO[bytes] | None = open(self._path, "wb")  # noqa: SIM115 - closed in close()
        self._writer: Writer | None = None
        try:
            # The Writer never finishes a chunk on its own (its chunk_size is out of
            # reach): we do it through the public Writer.flush(), which finishes the open
            # chunk and flushes the stream, so every chunk boundary also reaches the OS.
            writer = Writer(self._file, chunk_size=1 << 62, compression=_COMPRESSION[compression])
            writer.start(profile=profile)
        except BaseException:
            self._file.close()
            raise
        self._writer = writer
        #: the fast path of :meth:`write` (None: the writer's own ``add_message``)
        self._append = None if os.environ.get("TELEOP_MCAP_SLOW") else _MessageAppender.for_writer(writer)

    def _start_writer_process(self, chunk_size: int, flush_interval_s: float | None, profile: str,
                              compression: str) -> None:
        from teleop.common.runtime.mcapsink import WriterProcess

        self._file = None
        self._writer = None
        self._append = None
        try:
            self._proc = WriterProcess(self._path, {"chunk_size": chunk_size, "flush_interval_s": flush_interval_s,
                                                    "profile": profile, "compression": compression})
        except (OSError, RuntimeError) as exc:
            raise McapLogError(self._path, f"the writer process did not start: {exc}") from None

    @property
    def writer_thread_id(self) -> int | None:
        """The OS thread id of the background writer (None: no background writing)."""
        th = self._thread
        return th.native_id if th is not None else None

    # ------------------------------------------------------------ background writer
    def _writer_loop(self) -> None:
        """The background thread: takes the queue in batches and adds each message to
        the chunk (writer thread), or hands the batch to the writer process in one
        msgpack call and one ``write(2)``, outside the GIL (``background="process"``)."""
        q = self._queue
        assert q is not None
        proc = self._proc
        pop = q.popleft
        add = self._add
        lock = self._lock
        poll = WRITER_POLL_S if proc is None else SENDER_POLL_S
        while True:
            if not q:
                if self._stop:
                    return
                time.sleep(poll)
                continue
            try:
                with lock:
                    if proc is not None:
                        proc.send_messages([pop() for _ in range(min(len(q), _SENDER_BATCH))])
                    else:
                        for _ in range(min(len(q), _WRITER_BATCH)):
                            add(*pop())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                if proc is not None:
                    exc = _WriterProcessFailed(proc.failure() if isinstance(exc, OSError)
                                               else f"{type(exc).__name__}: {exc}")
                self._error = self._failed = exc
                q.clear()
                return
            if proc is None:
                time.sleep(0)  # let the control loop have the GIL between batches

    def pump(self) -> None:
        """``background="process"``: hands every queued message to the writer process
        now, on the caller's thread (one msgpack call and one ``write(2)`` per
        :data:`_SENDER_BATCH` messages). The real-time loop calls it in its slack after
        each step, so no other thread of the station takes the GIL inside a step to do
        it. A no-op for the other writers (and when nothing is queued).

        Raises:
            McapLogError: the writer process had failed.
        """
        q, proc = self._queue, self._proc
        if proc is None or not q:
            return
        if self._error is not None:
            self._raise_writer_error()
        pop = q.popleft
        with self._lock:
            try:
                while q:
                    proc.send_messages([pop() for _ in range(min(len(q), _SENDER_BATCH))])
            except OSError:
                self._error = self._failed = _WriterProcessFailed(proc.failure())
                q.clear()
        self._raise_writer_error()

    def _raise_writer_error(self) -> None:
        err = self._error
        if err is not None:
            self._error = None
            if isinstance(err, _WriterProcessFailed):
                raise McapLogError(self._path, f"the writer process failed: {err}") from None
            raise McapLogError(self._path, f"background writer failed: {type(err).__name__}: {err}") from err

    def _sync(self) -> None:
        """Waits until the writer thread has written every queued message (hands them
        to the writer process itself)."""
        q = self._queue
        if q is None:
            return
        if self._proc is not None and self._error is None:
            self.pump()  # under the lock: a batch of the sender thread is done too
            return
        while q and self._error is None and self._thread is not None and self._thread.is_alive():
            time.sleep(WRITER_POLL_S / 4)
        with self._lock:  # the last batch is done too
            pass
        self._raise_writer_error()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return (
            f"McapLog({str(self._path)!r}, chunk_size={self._chunk_size}, "
            f"flush_interval_s={self._flush_interval_s}, compression={self._compression!r}, "
            f"topics={list(self._topics)}, {state})"
        )

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def topics(self) -> dict[str, dict[str, str]]:
        """Topic -> {field: type} of every topic added so far (a copy)."""
        return {topic: dict(t.properties) for topic, t in self._topics.items()}

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise McapLogError(self._path, "log is closed")
        return self._writer

    def _check_open(self) -> None:
        if self._closed:
            raise McapLogError(self._path, "log is closed")

    def _ask_writer_process(self, method: Any, *args: Any) -> Any:
        try:
            return method(*args)
        except RuntimeError as exc:
            self._failed = exc
            raise McapLogError(self._path, f"the writer process failed: {exc}") from None

    def add_topic(self, topic: str, properties: Mapping[str, str]) -> None:
        """Declares a topic (a channel with its JSON schema).

        Adding the same topic again with the same properties does nothing.

        Args:
            topic: channel topic, e.g. ``"/master/state"``; the schema is named after it
                (``"master.state"``).
            properties: field name -> one of :data:`FIELD_TYPES` (``"array"`` is an
                array of numbers). Every message must carry exactly these fields.

        Raises:
            McapLogError: an unknown field type, a reserved field name, a topic
                redefined with other properties, or a closed log.
        """
        self._check_open()
        props = dict(properties)
        for name, kind in props.items():
            if kind not in FIELD_TYPES:
                raise McapLogError(
                    self._path,
                    f"topic {topic!r} field {name!r}: unknown type {kind!r}; "
                    f"known: {list(FIELD_TYPES)}",
                )
            if name == _LOG_TIME:
                raise McapLogError(self._path, f"topic {topic!r}: field name {name!r} is reserved")
        self._sync()
        if topic in self._topics:
            if self._topics[topic].properties != props:
                raise McapLogError(
                    self._path,
                    f"topic {topic!r} already added with {self._topics[topic].properties}, "
                    f"not {props}",
                )
            return
        if self._proc is not None:
            self._topics[topic] = _Topic(self._ask_writer_process(self._proc.add_topic, topic, props), props)
            return
        writer = self._open_writer()
        schema = {
            "type": "object",
            "properties": {name: FIELD_TYPES[kind] for name, kind in props.items()},
            "required": list(props),
            "additionalProperties": False,
        }
        schema_bytes = json.dumps(schema, separators=(",", ":")).encode()
        schema_name = topic.strip("/").replace("/", ".") or topic
        schema_id = writer.register_schema(name=schema_name, encoding="jsonschema", data=schema_bytes)
        channel_id = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        self._topics[topic] = _Topic(channel_id, props)
        # Schema and channel records sit in the open chunk too.
        self._pending += len(schema_bytes) + len(schema_name) + 2 * len(topic) + 64

    def write(
        self,
        topic: str,
        log_time_ns: int,
        payload: Mapping[str, Any],
        *,
        publish_time_ns: int | None = None,
    ) -> None:
        """Writes one message.

        Args:
            topic: a topic added with :meth:`add_topic`.
            log_time_ns: log time [ns], an int >= 0.
            payload: exactly the topic's fields; values are float, int, str, bool,
                lists of floats, numpy arrays or numpy scalars.
            publish_time_ns: publish time [ns]; defaults to ``log_time_ns``.

        Raises:
            UnknownTopicError: the topic was never added (a ``KeyError``).
            McapLogError: missing or extra fields, a bad time, a value that cannot be
                encoded, or a closed log.
        """
        try:
            entry = self._topics[topic]
        except KeyError:
            raise UnknownTopicError(self._path, topic, self._topics) from None
        if self._closed:
            raise McapLogError(self._path, "log is closed")
        if payload.keys() != entry.fields:
            raise self._fields_error(topic, entry, payload)
        if type(log_time_ns) is not int or log_time_ns < 0:
            log_time_ns = self._check_time(topic, "log_time_ns", log_time_ns)
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        elif type(publish_time_ns) is not int or publish_time_ns < 0:
            publish_time_ns = self._check_time(topic, "publish_time_ns", publish_time_ns)
        if type(payload) is not dict:
            payload = dict(payload)
        data: bytes
        if _orjson_dumps is not None:
            try:
                data = _orjson_dumps(payload, option=_ORJSON_OPTS)
            except TypeError as exc:  # orjson.JSONEncodeError is a TypeError
                raise McapLogError(self._path, f"topic {topic!r}: {exc}") from None
        else:
            try:
                text = _encode(payload)
            except ValueError:  # a non-finite float: write it as null
                text = _encode(_finite(payload))
            except TypeError as exc:
                raise McapLogError(self._path, f"topic {topic!r}: {exc}") from None
            data = text.encode()
        sequence = entry.sequence
        entry.sequence = (sequence + 1) & 0xFFFFFFFF
        q = self._queue
        if q is None:
            self._add(entry.channel_id, log_time_ns, data, publish_time_ns, sequence)
            return
        if self._error is not None:
            self._raise_writer_error()
        q.append((entry.channel_id, log_time_ns, data, publish_time_ns, sequence))
        n = len(q)
        if n > self.queue_peak:
            self.queue_peak = n
            if n > self._queue_limit:
                self._wait_for_room()

    def _wait_for_room(self) -> None:
        q = self._queue
        assert q is not None
        self.queue_waits += 1
        if self._proc is not None:
            self.pump()
            return
        while len(q) > self._queue_limit // 2 and self._error is None:
            time.sleep(WRITER_POLL_S / 4)
        self._raise_writer_error()

    def _add(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int, sequence: int) -> None:
        """Adds one encoded message to the open chunk; finishes the chunk when due."""
        if self._append is not None:
            self._append.add(channel_id, log_time_ns, data, publish_time_ns, sequence)
        else:
            self._open_writer().add_message(channel_id, log_time_ns, data, publish_time_ns, sequence)
        self._pending += _MESSAGE_OVERHEAD + len(data)
        if self._pending > self._chunk_size or (
            self._flush_interval_s is not None
            and time.monotonic() - self._last_chunk >= self._flush_interval_s
        ):
            self._flush()

    def _fields_error(self, topic: str, entry: _Topic, payload: Mapping[str, Any]) -> McapLogError:
        missing = sorted(entry.fields - payload.keys())
        extra = sorted(set(payload.keys()) - entry.fields)
        return McapLogError(
            self._path, f"topic {topic!r}: payload fields differ, missing {missing}, extra {extra}"
        )

    def _check_time(self, topic: str, name: str, value: Any) -> int:
        try:
            ns = int(value.__index__())  # ints and numpy integers, not floats
        except (AttributeError, TypeError):
            raise McapLogError(
                self._path, f"topic {topic!r}: {name} must be an int [ns], got {value!r}"
            ) from None
        if not 0 <= ns < 1 << 64:
            raise McapLogError(
                self._path, f"topic {topic!r}: {name} must be in [0, 2**64) [ns], got {ns}"
            )
        return ns

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Writes a metadata record and flushes it to the OS at once.

        Args:
            name: record name (``"scenario"``, ``"station"``, ``"versions"``).
            data: key -> value, both strings.

        Raises:
            McapLogError: a non-string key or value, or a closed log.
        """
        self._check_open()
        self._sync()
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise McapLogError(
                    self._path,
                    f"metadata {name!r} key {key!r}: keys and values must be str, "
                    f"got {type(key).__name__} -> {type(value).__name__}",
                )
        if self._proc is not None:
            self._ask_writer_process(self._proc.add_metadata, name, dict(data))
            return
        self._open_writer().add_metadata(name, dict(data))
        assert self._file is not None
        self._file.flush()  # the record is outside any chunk: push it out now

    def flush(self) -> None:
        """Finishes the open chunk (if it holds a message) and flushes the file to the OS
        (with background writing: once every message queued so far is in it).

        Raises:
            McapLogError: the log is closed.
        """
        self._check_open()
        self._sync()
        if self._proc is not None:
            self._ask_writer_process(self._proc.flush)
            return
        self._flush()

    def _flush(self) -> None:
        self._open_writer().flush()  # public mcap API: finish chunk + stream.flush()
        self._pending = 0
        self._last_chunk = time.monotonic()

    def close(self) -> None:
        """Writes what is queued, finishes the last chunk, writes the summary and
        footer, closes the file.

        Idempotent.

        Raises:
            McapLogError: the background writer had failed (the file is closed all the same).
        """
        self._end(complete=True)

    def close_incomplete(self) -> None:
        """Writes what is queued and finishes the open chunk, then closes the file without
        its summary and footer: the file reads as a log that did not end in order
        (:func:`is_complete` is False; what the writer process does when its station
        died). Idempotent."""
        self._end(complete=False)

    def _end(self, *, complete: bool) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop = True
            thread.join()
        if self._closed:
            return
        self._closed = True
        proc = self._proc
        if proc is not None:
            try:
                if self._failed is None and complete:
                    self._ask_writer_process(proc.close)
            finally:
                proc.abandon()
            self._raise_writer_error()
            return
        writer, self._writer = self._writer, None
        assert writer is not None and self._file is not None
        try:
            if self._failed is None:
                if complete:
                    writer.finish()
                elif self._pending:
                    writer.flush()
        finally:
            self._file.close()
        self._raise_writer_error()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- reading


class _Truncated(Exception):
    """The file ended inside a record."""


class _PrefixFile:
    """Read-only file view whose short reads raise :class:`_Truncated`.

    mcap's ``ReadDataStream`` raises only when a read returns nothing; a read cut in
    the middle would otherwise hand a partial chunk to the decompressor.
    """

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file

    def read(self, size: int = -1) -> bytes:
        data = self._file.read(size)
        if size >= 0 and len(data) < size:
            raise _Truncated
        return data


def _records(path: str | os.PathLike[str], *, emit_chunks: bool) -> Iterator[Any]:
    """Records of a complete or truncated MCAP file, in file order.

    Stops cleanly at a truncation. Chunks are CRC-checked when broken up.

    Raises:
        McapLogError: the file is not MCAP or is corrupted (not merely truncated).
        OSError: the file cannot be opened.
    """
    with open(path, "rb") as file:
        reader = StreamReader(
            _PrefixFile(file),  # type: ignore[arg-type]
            emit_chunks=emit_chunks,
            validate_crcs=not emit_chunks,
        )
        try:
            yield from reader.records
        except _Truncated:
            return
        except InvalidMagic:
            raise McapLogError(path, "not an MCAP file (bad magic)") from None
        except CRCValidationError as exc:
            raise McapLogError(path, f"corrupted: {exc}") from None
        except (McapError, struct.error, UnicodeDecodeError) as exc:
            raise McapLogError(path, f"corrupted: {type(exc).__name__}: {exc}") from None


class _Scan:
    """One pass over a file's messages that also collects its channels and schemas."""

    def __init__(self, path: str | os.PathLike[str], topics: Iterable[str] | None) -> None:
        self.path = path
        self.wanted = None if topics is None else frozenset(topics)
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}

    def messages(self) -> Iterator[LoggedMessage]:
        channels, schemas, wanted = self.channels, self.schemas, self.wanted
        keep: dict[int, bool] = {}
        loads = json.loads
        for record in _records(self.path, emit_chunks=False):
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise McapLogError(
                        self.path, f"message on channel {record.channel_id} before its channel record"
                    )
                if keep[record.channel_id]:
                    yield LoggedMessage(
                        channel.topic, record.log_time, record.publish_time, loads(record.data)
                    )
            elif isinstance(record, Channel):
                channels[record.id] = record
                keep[record.id] = wanted is None or record.topic in wanted
            elif isinstance(record, Schema):
                schemas[record.id] = record

    def properties(self, topic: str) -> dict[str, str]:
        """Field -> type name from the topic's JSON schema ({} if none or foreign)."""
        for channel in self.channels.values():
            if channel.topic == topic and channel.schema_id in self.schemas:
                schema = self.schemas[channel.schema_id]
                if schema.encoding != "jsonschema":
                    return {}
                try:
                    props = json.loads(schema.data).get("properties", {})
                    return {name: _kind(spec.get("type", "")) for name, spec in props.items()}
                except (ValueError, AttributeError):
                    return {}
        return {}


def _kind(json_type: Any) -> str:
    """Column kind of a JSON-schema ``type``: a nullable ``["number", "null"]`` is a number."""
    if isinstance(json_type, list):
        rest = [t for t in json_type if t != "null"]
        return str(rest[0]) if len(rest) == 1 else ""
    return str(json_type)


def read_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[LoggedMessage]:
    """Messages of a log, in file (write) order.

    Works on complete files and on truncated files of killed processes: it yields
    every message of every complete chunk and stops at the truncation.

    Args:
        path: the MCAP file.
        topics: only these topics (all when None).

    Yields:
        :class:`LoggedMessage` per message.

    Raises:
        McapLogError: not an MCAP file, or corrupted.
        OSError: the file cannot be opened.
    """
    return _Scan(path, topics).messages()


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records of a log, name -> {key: value} (a later record of the same
    name replaces an earlier one).

    Tolerant of truncated files: returns the records before the truncation.

    Raises:
        McapLogError: not an MCAP file, or corrupted.
        OSError: the file cannot be opened.
    """
    out: dict[str, dict[str, str]] = {}
    for record in _records(path, emit_chunks=True):  # chunks are skipped undecoded
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out


def _integers(values: list[Any]) -> np.ndarray:
    """An integer column: int64, or uint64 when a value is above int64 (sequence numbers
    are unsigned 64-bit), or object (Python ints) when neither holds every value."""
    try:
        return np.asarray(values, dtype=np.int64)
    except OverflowError:
        pass
    try:
        return np.asarray(values, dtype=np.uint64)
    except OverflowError:
        return np.asarray(values, dtype=object)


def _column(values: list[Any], kind: str, topic: str, field: str, path: Any) -> np.ndarray:
    try:
        if kind in ("number", "array"):
            column = np.asarray(values, dtype=np.float64)  # None -> nan
            if kind == "array" and column.ndim == 1 and column.size == 0:
                column = column.reshape(0, 0)
            return column
        if kind == "integer":
            return _integers(values)
        if kind == "boolean":
            return np.asarray(values, dtype=bool)
        if kind == "string":
            return np.asarray(values, dtype=str)
        return np.asarray(values)
    except (ValueError, TypeError, OverflowError) as exc:
        raise McapLogError(path, f"topic {topic!r} field {field!r} cannot be stacked: {exc}") from None


def read_arrays(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """Columns of several topics in one pass (see :func:`read_topic_arrays`).

    Args:
        path: the MCAP file (complete or truncated).
        topics: only these topics (all channels of the file when None); a requested
            topic absent from the file is left out of the result.

    Returns:
        topic -> columns, for every channel of the file (among ``topics``), including
        channels with no message (columns of length 0).

    Raises:
        McapLogError: not an MCAP file, corrupted, or a field that cannot be stacked.
        OSError: the file cannot be opened.
    """
    scan = _Scan(path, topics)
    times: dict[str, list[int]] = {}
    fields: dict[str, dict[str, list[Any]]] = {}
    for msg in scan.messages():
        t = times.get(msg.topic)
        if t is None:
            t = times[msg.topic] = []
            fields[msg.topic] = {}
        cols = fields[msg.topic]
        n = len(t)
        t.append(msg.log_time_ns)
        for name, value in msg.data.items():
            col = cols.get(name)
            if col is None:  # a field that earlier messages lacked
                col = cols[name] = [None] * n
            col.append(value)
        for name, col in cols.items():
            if len(col) == n:  # a field this message lacks
                col.append(None)
    out: dict[str, dict[str, np.ndarray]] = {}
    for channel in scan.channels.values():
        topic = channel.topic
        if scan.wanted is not None and topic not in scan.wanted:
            continue
        kinds = scan.properties(topic)
        result = {_LOG_TIME: np.asarray(times.get(topic, []), dtype=np.int64) * 1e-9}
        cols = fields.get(topic, {})
        for name in list(kinds) + [n for n in cols if n not in kinds]:
            result[name] = _column(cols.get(name, []), kinds.get(name, ""), topic, name, path)
        out[topic] = result
    return out


def read_topic_arrays(path: str | os.PathLike[str], topic: str) -> dict[str, np.ndarray]:
    """One topic as columns.

    Args:
        path: the MCAP file (complete or truncated).
        topic: the topic to read.

    Returns:
        ``"log_time"``: log times [s], shape (N,) float; then each field of the topic's
        schema (and any other field found): ``"number"`` -> float (N,) with nan for
        null, ``"integer"`` -> int64 (N,), ``"boolean"`` -> bool (N,), ``"string"`` ->
        str (N,), ``"array"`` -> float (N, k) (shape (0, 0) when N = 0).

    Raises:
        UnknownTopicError: the file has no such channel (a ``KeyError``).
        McapLogError: not an MCAP file, corrupted, or a field that cannot be stacked.
        OSError: the file cannot be opened.
    """
    arrays = read_arrays(path, [topic])
    if topic not in arrays:
        raise UnknownTopicError(path, topic, sorted({ch.topic for ch in _channels(path)}))
    return arrays[topic]


def _channels(path: str | os.PathLike[str]) -> list[Channel]:
    """Channel records of a file (chunks decoded, messages skipped)."""
    return [r for r in _records(path, emit_chunks=False) if isinstance(r, Channel)]


def is_complete(path: str | os.PathLike[str]) -> bool:
    """Whether the file ends with a footer record and the closing magic (a log that
    was closed, not a killed process's).

    Raises:
        OSError: the file cannot be opened.
    """
    with open(path, "rb") as file:
        size = file.seek(0, os.SEEK_END)
        if size < len(_MAGIC) + _FOOTER_TAIL:
            return False
        file.seek(0)
        if file.read(len(_MAGIC)) != _MAGIC:
            return False
        file.seek(size - _FOOTER_TAIL)
        tail = file.read(_FOOTER_TAIL)
    opcode, length = struct.unpack_from("<BQ", tail)
    return opcode == Opcode.FOOTER and length == 20 and tail.endswith(_MAGIC)

