"""Process hygiene (issue 10, item 6): SIGINT or SIGTERM to the ``teleop demo`` parent
stops both stations through their own clean shutdown; both logs are complete (footer,
readable to the end by the mcap reader), no traceback, exit 130/143."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from teleop.common.runtime.mcaplog import is_complete, read_topic_arrays


def _wait_for(path: Path, topic: str, t: float, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if path.exists():
            try:
                cols = read_topic_arrays(path, topic)
                if len(cols.get("t", [])) and cols["t"][-1] >= t:
                    return
            except Exception:  # being written: retry
                pass
        time.sleep(0.2)
    raise AssertionError(f"{path} did not reach t = {t} s")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (not yet reaped by a dead parent) counts as gone
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_to_demo_parent_stops_both_stations_cleanly(sig: signal.Signals, tmp_path: Path) -> None:
    out = tmp_path / "demo"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    parent = subprocess.Popen([sys.executable, "-m", "teleop", "demo", "--duration", "60", "--no-plot",
                               "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env)
    try:
        _wait_for(out / "master.mcap", "/master/state", 0.5, parent)
        _wait_for(out / "slave.mcap", "/slave/state", 0.5, parent)
        kids = _children(parent.pid)
        assert len(kids) == 2, kids
        parent.send_signal(sig)
        stdout, stderr = parent.communicate(timeout=45)
    finally:
        if parent.poll() is None:
            parent.kill()
    assert parent.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr, stderr
    assert signal.Signals(sig).name in stderr
    assert not [k for k in kids if _alive(k)], "no station left running, orphaned"
    for role in ("master", "slave"):
        path = out / f"{role}.mcap"
        assert is_complete(path), f"{role}.mcap has no footer"
        with path.open("rb") as f:
            reader = make_reader(f)
            n = sum(1 for _ in reader.iter_messages())
            assert reader.get_summary() is not None
        assert n > 100
        t = read_topic_arrays(path, f"/{role}/state")["t"]
        assert 0.5 <= t[-1] < 60.0, "stopped early, by the signal"


def test_sigkilled_demo_parent_takes_no_station_with_it_uncleanly(tmp_path: Path) -> None:
    """The parent cannot react to SIGKILL; its stations get SIGTERM from the kernel
    (parent-death signal) and still end through their clean shutdown."""
    out = tmp_path / "demo"
    parent = subprocess.Popen([sys.executable, "-m", "teleop", "demo", "--duration", "60", "--no-plot",
                               "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        _wait_for(out / "slave.mcap", "/slave/state", 0.5, parent)
        kids = _children(parent.pid)
        assert len(kids) == 2, kids
        parent.kill()
        parent.communicate(timeout=30)
    finally:
        if parent.poll() is None:
            parent.kill()
    deadline = time.monotonic() + 30
    while [k for k in kids if _alive(k)] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [k for k in kids if _alive(k)], "a station outlived its killed demo"
    for role in ("master", "slave"):
        assert is_complete(out / f"{role}.mcap"), f"{role}.mcap has no footer"
