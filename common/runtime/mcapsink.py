"""The MCAP log's writer process: chunks, compression and file I/O outside the station.

``McapLog(background="process")`` checks and encodes each message on the caller's
thread and queues the bytes; the real-time loop (:meth:`McapLog.pump`) or a sender
thread hands them, in batches, through a pipe to a child process (``python -m
teleop.common.runtime.mcapsink``) that replays the same calls on an in-line
:class:`~teleop.common.runtime.mcaplog.McapLog`. The file is the one an in-line log
makes, byte for byte; what leaves the station's process is the work that held its
interpreter lock: finishing a chunk (the message index, the CRC, the record framing
around zstd), about 0.5 ms every chunk. Measured (``benchmarks/bench_arm.py
--log-writers thread,process``, 1 kHz arm stations, native kernel, ``SCHED_FIFO``,
quiet): deadline misses 0.21-0.28 % with a writer thread, 0.005-0.010 % with the
writer process.

Protocol (msgpack, self-delimiting, in both directions):

* caller -> writer: ``["m", [[channel_id, log_time, data, publish_time, sequence], ...]]``
  (no reply), ``["t", topic, {field: type}]`` (reply ``["ok", channel_id]``),
  ``["d", name, {key: value}]``, ``["f"]`` (flush), ``["c"]`` (close) (reply ``["ok"]``);
* writer -> caller: the replies, or ``["err", text]``, after which the writer exits 1.

End of input without ``["c"]`` (the station was killed): the writer finishes the open
chunk with every message it received and closes the file without its summary, so the
file reads as what it is, a log whose owner did not close it
(:func:`~teleop.common.runtime.mcaplog.is_complete` is False) and loses only what was
still queued in the dead process (a sender poll's worth). SIGINT and SIGTERM are
ignored: a terminal's Ctrl-C reaches the whole process group, and the station decides
when its log ends.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO, Any

import msgpack

__all__ = ["WriterProcess", "main"]

#: Linux F_SETPIPE_SZ: the pipe holds this many bytes before a sender blocks
_PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031


class WriterProcess:
    """The caller's end: spawns the writer and talks to it.

    Args:
        path: the MCAP file the writer creates.
        options: :class:`McapLog` keyword arguments of the writer's in-line log
            (``chunk_size``, ``flush_interval_s``, ``profile``, ``compression``).

    Raises:
        RuntimeError: the writer could not start (its message is the error's text).
    """

    def __init__(self, path: Path, options: dict[str, Any]) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "teleop.common.runtime.mcapsink", str(path), json.dumps(options)],
            # stderr: the station's own (a traceback of the writer shows where the station's does;
            # a pipe nobody reads could fill and stop the writer)
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, close_fds=True,
            bufsize=0)  # unbuffered: a read returns what has arrived
        assert self._proc.stdin is not None and self._proc.stdout is not None
        try:
            fcntl.fcntl(self._proc.stdin.fileno(), _F_SETPIPE_SZ, _PIPE_BYTES)
        except OSError:
            pass  # not Linux, or above the pipe-max-size: the default 64 KiB
        self._fd = self._proc.stdin.fileno()
        self._replies = msgpack.Unpacker(self._proc.stdout, raw=False)
        self._pack = msgpack.Packer(use_bin_type=True).pack
        try:
            self._reply()  # the writer's file is open (or its error)
        except BaseException:
            self.abandon()
            raise

    @property
    def pid(self) -> int:
        """The writer's process id."""
        return self._proc.pid

    def _send(self, frame: list[Any]) -> None:
        data = memoryview(self._pack(frame))
        while data:
            data = data[os.write(self._fd, data):]  # the interpreter lock is released in write(2)

    def _reply(self) -> Any:
        try:
            reply = next(self._replies)
        except (StopIteration, msgpack.UnpackException, ValueError):
            raise RuntimeError(self._exit_text()) from None
        if reply[0] != "ok":
            raise RuntimeError(str(reply[1]))
        return reply[1] if len(reply) > 1 else None

    def _exit_text(self) -> str:
        rc = self._proc.wait()
        return f"the log's writer process ended (exit status {rc}; its traceback, if any, is on standard error)"

    def failure(self) -> str:
        """Why the writer stopped taking messages (after a send failed)."""
        for reply in self._replies:  # the writer wrote its error, then exited
            if reply[0] == "err":
                self._proc.wait()
                return str(reply[1])
        return self._exit_text()

    def send_messages(self, batch: list[tuple[int, int, bytes, int, int]]) -> None:
        """Hands queued messages to the writer (no reply).

        Raises:
            OSError: the writer is gone (``BrokenPipeError``); :meth:`failure` says why.
        """
        self._send(["m", batch])

    def add_topic(self, topic: str, properties: dict[str, str]) -> int:
        """Declares a topic in the writer's log; returns its channel id."""
        return self._call(["t", topic, properties])

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Writes a metadata record (flushed to the OS by the writer)."""
        self._call(["d", name, data])

    def flush(self) -> None:
        """Returns once every message sent so far is in a finished chunk, flushed."""
        self._call(["f"])

    def close(self) -> None:
        """Finishes the file (summary and footer) and waits for the writer to exit."""
        try:
            self._call(["c"])
        finally:
            self.abandon()

    def abandon(self) -> None:
        """Closes the pipe (the writer then ends the file without its summary) and waits."""
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass
        try:
            self._proc.wait(30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def _call(self, frame: list[Any]) -> Any:
        try:
            self._send(frame)
        except OSError:
            raise RuntimeError(self.failure()) from None
        return self._reply()


def _serve(path: str, options: dict[str, Any], inp: IO[bytes], out: IO[bytes]) -> int:
    """The writer's loop: replays the caller's frames on an in-line log."""
    from teleop.common.runtime.mcaplog import McapLog

    pack = msgpack.Packer(use_bin_type=True).pack

    def reply(*fields: Any) -> None:
        out.write(pack(list(fields)))
        out.flush()

    try:
        log = McapLog(path, **options)
    except Exception as exc:  # noqa: BLE001 - reported to the caller
        reply("err", f"{type(exc).__name__}: {exc}")
        return 1
    reply("ok")
    add = log._add  # noqa: SLF001 - the caller already checked and encoded every message
    op = ""
    try:
        for frame in msgpack.Unpacker(inp, raw=False, max_buffer_size=1 << 30):
            op = frame[0]
            if op == "m":
                for m in frame[1]:
                    add(*m)
            elif op == "t":
                log.add_topic(frame[1], frame[2])
                reply("ok", log._topics[frame[1]].channel_id)  # noqa: SLF001
            elif op == "d":
                log.add_metadata(frame[1], frame[2])
                reply("ok")
            elif op == "f":
                log.flush()
                reply("ok")
            elif op == "c":
                log.close()
                reply("ok")
                return 0
            else:
                raise ValueError(f"unknown frame {op!r}")
    except Exception as exc:  # noqa: BLE001 - reported to the caller, then the file is ended
        try:
            reply("err", f"{type(exc).__name__}: {exc}")
        except OSError:
            pass
        log.close_incomplete()
        return 1
    log.close_incomplete()  # end of input without "c": the caller died
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the writer process: ``mcapsink PATH OPTIONS_JSON``."""
    args = sys.argv[1:] if argv is None else argv
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    try:
        os.nice(10)  # the log can wait; the station's network threads cannot
    except OSError:
        pass
    # unbuffered input: a buffered read would wait to fill its buffer before a frame is seen
    inp = os.fdopen(sys.stdin.fileno(), "rb", buffering=0, closefd=False)
    return _serve(args[0], json.loads(args[1]), inp, sys.stdout.buffer)


if __name__ == "__main__":
    sys.exit(main())
