"""Tests of McapLog(background="process"): the writer process of teleop.common.runtime.mcapsink.

Real child processes, real pipes, real MCAP files read back.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _support import run_and_sigkill
from teleop.common.runtime.mcaplog import McapLog, McapLogError, is_complete, read_messages, read_metadata

MS = 1_000_000  # [ns]


def _write_stream(log: McapLog) -> None:
    """Several chunks, two topics, one out of time order, metadata and a flush mid-stream."""
    log.add_topic("/a", {"t": "number", "x": "array"})
    log.add_topic("/b", {"t": "number", "s": "string"})
    for k in range(600):
        log.write("/a", 10 * k, {"t": k * 1e-3, "x": np.arange(3.0) * k})
        if k % 7 == 0:
            log.write("/b", 10 * k - 5 if k else 3, {"t": k * 1e-3, "s": "e" * (k % 13)})
        if k == 250:
            log.add_metadata("mid", {"k": str(k)})
        if k == 400:
            log.flush()


def test_the_writer_process_writes_the_in_line_logs_bytes(tmp_path: Path) -> None:
    """The same calls give the same file in line, on a writer thread and in a writer process."""
    files = {}
    for background in (False, "thread", "process"):
        path = tmp_path / f"{background}.mcap"
        with McapLog(path, chunk_size=2048, flush_interval_s=None, metadata={"m": {"k": "v"}},
                     background=background, queue_limit=100) as log:
            _write_stream(log)
        files[background] = path.read_bytes()
    assert files[False] == files["thread"] == files["process"]
    assert is_complete(tmp_path / "process.mcap")
    assert len(list(read_messages(tmp_path / "process.mcap"))) == 600 + 86
    assert read_metadata(tmp_path / "process.mcap") == {"m": {"k": "v"}, "mid": {"k": "250"}}


def test_flush_puts_every_message_in_the_file_while_it_is_open(tmp_path: Path) -> None:
    path = tmp_path / "open.mcap"
    log = McapLog(path, chunk_size=1 << 20, flush_interval_s=None, background="process")
    try:
        log.add_topic("/a", {"t": "number"})
        for k in range(50):
            log.write("/a", k * MS, {"t": k * 1e-3})
        log.flush()
        assert [m.data["t"] for m in read_messages(path)] == [k * 1e-3 for k in range(50)]
        assert not is_complete(path)
    finally:
        log.close()
    assert is_complete(path)


def test_writer_process_errors_name_what_failed(tmp_path: Path) -> None:
    # a file that cannot be created: the writer's own error, at construction
    with pytest.raises(McapLogError, match="did not start.*FileNotFoundError"):
        McapLog(tmp_path / "no" / "such" / "dir.mcap", background="process")
    with pytest.raises(McapLogError, match="background must be"):
        McapLog(tmp_path / "x.mcap", background="elsewhere")  # type: ignore[arg-type]
    # the caller's checks still run on the caller's side, before anything is sent
    with McapLog(tmp_path / "y.mcap", background="process") as log:
        log.add_topic("/a", {"t": "number"})
        with pytest.raises(McapLogError, match="payload fields differ"):
            log.write("/a", 0, {"t": 0.0, "u": 1.0})
        with pytest.raises(McapLogError, match="already added"):
            log.add_topic("/a", {"t": "integer"})
    with pytest.raises(McapLogError, match="closed"):
        log.write("/a", 0, {"t": 0.0})


def test_a_dead_writer_process_is_raised_by_the_callers_next_call(tmp_path: Path) -> None:
    """The writer killed under the log: the caller's next call says so (nothing is silently lost)."""
    log = McapLog(tmp_path / "x.mcap", flush_interval_s=None, background="process")
    log.add_topic("/a", {"t": "number"})
    log.write("/a", 0, {"t": 0.0})
    os.kill(log._proc.pid, signal.SIGKILL)  # noqa: SLF001
    with pytest.raises(McapLogError, match="writer process failed.*exit status -9"):
        for k in range(1, 10_000):
            log.write("/a", k, {"t": float(k)})
            if k % 100 == 0:
                log.flush()
    log.close()  # ends quietly: the error was raised once
    with pytest.raises(McapLogError, match="closed"):
        log.write("/a", 0, {"t": 0.0})


_STATION = """
import sys, time
from teleop.common.runtime.mcaplog import McapLog
log = McapLog(sys.argv[1], chunk_size=1 << 20, flush_interval_s=0.5, background="process",
              metadata={"station": {"role": "slave"}})
log.add_topic("/slave/state", {"t": "number", "seq": "integer"})
print("ready", flush=True)
seq = 0
while True:
    now = time.time_ns()
    log.write("/slave/state", now, {"t": now * 1e-9, "seq": seq})
    seq += 1
    time.sleep(0.001)
"""


def test_a_killed_station_leaves_every_message_it_handed_over(tmp_path: Path) -> None:
    """SIGKILL of the writing process: the writer process sees its input end, finishes the
    open chunk with everything it was handed and closes the file without a summary (the
    file says the log did not end in order); the loss is the sender's poll, not a chunk."""
    path = tmp_path / "killed.mcap"
    killed_ns = run_and_sigkill(_STATION, path, 1.2)
    deadline = time.monotonic() + 10
    while not _no_writer_holds(path) and time.monotonic() < deadline:
        time.sleep(0.05)  # the orphaned writer ends the file on its own
    assert not is_complete(path)
    assert read_metadata(path) == {"station": {"role": "slave"}}
    msgs = list(read_messages(path))
    assert [m.data["seq"] for m in msgs] == list(range(len(msgs)))  # a clean prefix
    assert len(msgs) > 500
    # the 0.5 s chunk timer alone would lose up to 0.5 s; the writer kept everything handed over
    assert killed_ns - msgs[-1].log_time_ns < 0.1e9, f"lost {(killed_ns - msgs[-1].log_time_ns) * 1e-9:.3f} s"


def _no_writer_holds(path: Path) -> bool:
    """True once no process holds ``path`` open for writing (the orphaned writer is done)."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                if os.readlink(f"/proc/{pid}/fd/{fd}") == str(path):
                    return False
        except OSError:
            continue
    return True


def test_ctrl_c_to_the_process_group_does_not_end_the_log(tmp_path: Path) -> None:
    """SIGINT and SIGTERM reach the writer too when sent to a process group; it ignores
    them and the owner still closes the log in order."""
    log = McapLog(tmp_path / "x.mcap", flush_interval_s=None, background="process")
    log.add_topic("/a", {"t": "number"})
    log.write("/a", 0, {"t": 0.0})
    for sig in (signal.SIGINT, signal.SIGTERM):
        os.kill(log._proc.pid, sig)  # noqa: SLF001
    time.sleep(0.2)
    log.write("/a", 1, {"t": 1.0})
    log.close()
    assert is_complete(tmp_path / "x.mcap")
    assert [m.data["t"] for m in read_messages(tmp_path / "x.mcap")] == [0.0, 1.0]


def test_log_writer_key_picks_the_writer(monkeypatch: pytest.MonkeyPatch) -> None:
    from teleop.common.errors import ConfigError
    from teleop.common.runtime.process import log_writer
    from teleop.common.runtime.scenario import load_scenario

    monkeypatch.delenv("TELEOP_LOG_INLINE", raising=False)
    rt = 'scenario.clock="realtime"'
    assert log_writer(load_scenario(None, [rt])) == "process"
    assert log_writer(load_scenario(None, [])) is False  # lockstep: in line
    assert log_writer(load_scenario(None, [rt, 'log.writer="thread"'])) == "thread"
    assert log_writer(load_scenario(None, ['log.writer="process"'])) == "process"
    monkeypatch.setenv("TELEOP_LOG_INLINE", "1")
    assert log_writer(load_scenario(None, [rt])) is False
    with pytest.raises(ConfigError) as exc:
        load_scenario(None, ['log.writer="disk"'])
    assert exc.value.key == "log.writer"


_PUMPED = """
import sys, time
import teleop.common.runtime.mcaplog as m
m.SENDER_POLL_S = 3600.0  # the sender thread never wakes: only pump() hands messages over
log = m.McapLog(sys.argv[1], chunk_size=1 << 20, flush_interval_s=None, background="process")
log.add_topic("/a", {"seq": "integer"})
for seq in range(300):
    log.write("/a", seq, {"seq": seq})
    if seq % 10 == 9:
        log.pump()  # as the real-time loop does after each step
print("ready", flush=True)
time.sleep(3600)
"""


def test_pump_hands_the_queue_over_on_the_callers_thread(tmp_path: Path) -> None:
    """What the loop pumped is the writer's, even if the station dies the next instant."""
    path = tmp_path / "pumped.mcap"
    run_and_sigkill(_PUMPED, path, 0.0)
    deadline = time.monotonic() + 10
    while not _no_writer_holds(path) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [m.data["seq"] for m in read_messages(path)] == list(range(300))


def test_deferred_records_are_written_at_commit_in_write_order(tmp_path: Path) -> None:
    """Recorder.defer: the real-time loop encodes a step's records after the step; the
    log is the one immediate writes give (same records, same order)."""
    from teleop.common.runtime.recorder import Recorder

    topics = {"/a": {"t": "number"}, "/b": {"t": "number", "s": "string"}}
    files = []
    for defer in (False, True):
        path = tmp_path / f"{defer}.mcap"
        log = McapLog(path, flush_interval_s=None)
        rec = Recorder(log, memory=True, topics=topics)
        if defer:
            rec.defer()
        for k in range(20):
            rec.write("/a", k, {"t": float(k)})
            rec.write("/b", k, {"t": float(k), "s": str(k)})
            if defer and k == 9:
                assert rec.columns("/a") == {}  # nothing written before the commit
                rec.commit()
                assert rec.columns("/a")["t"].tolist() == [float(i) for i in range(10)]
        rec.close()  # writes what is still deferred
        files.append(path.read_bytes())
        assert rec.columns("/b")["s"].tolist() == [str(k) for k in range(20)]
    assert files[0] == files[1]
