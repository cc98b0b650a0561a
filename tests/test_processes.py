"""Two real station processes over Zenoh: lockstep determinism, real-time rates,
a killed master, and two hosts in network namespaces."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from _support import SHORT_PRESS, make_scenario, veth_namespaces
from teleop.common.runtime.mcaplog import is_complete, read_messages, read_topic_arrays
from teleop.demo import free_port, loopback_overrides
from teleop.runner import run_inprocess


def messages(path: Path) -> list[tuple]:
    return [(m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True)) for m in read_messages(path)]


LOCKSTEP = [*SHORT_PRESS, "scenario.duration=2.5", 'scenario.clock="lockstep"',
            "channel.master_to_slave.loss={kind=\"bernoulli\", p=0.05}"]


def test_lockstep_same_seed_identical_logs_and_equal_to_inprocess(station_pair, tmp_path: Path) -> None:
    a = station_pair(LOCKSTEP, tmp_path / "a")
    b = station_pair(LOCKSTEP, tmp_path / "b")
    for role in ("master", "slave"):
        ma, mb = messages(a / f"{role}.mcap"), messages(b / f"{role}.mcap")
        assert len(ma) > 1000
        assert ma == mb, f"{role} logs differ between two lockstep runs of the same seed"
    # The in-process transport gives the same messages as two processes over Zenoh.
    run_inprocess(make_scenario(*LOCKSTEP), log_dir=tmp_path / "inproc", memory=False)
    for role in ("master", "slave"):
        assert messages(tmp_path / "inproc" / f"{role}.mcap") == messages(a / f"{role}.mcap")
    # Another seed changes the channel: the logs differ.
    c = station_pair([*LOCKSTEP, "scenario.seed=7"], tmp_path / "c")
    assert messages(c / "slave.mcap") != messages(a / "slave.mcap")
    rep = json.loads((a / "slave.json").read_text())
    assert rep["channel"]["dropped"] > 0 and rep["channel"]["rejected"] == 0


def _fifo_allowed() -> bool:
    """Whether a process here may take SCHED_FIFO (tried in a child, so this one keeps its own)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def test_realtime_run_holds_its_rates(station_pair, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TELEOP_RT_PRIORITY", raising=False)  # the default, scenario.rt_priority = 10
    out = station_pair([*SHORT_PRESS, "scenario.duration=3.0", 'scenario.clock="realtime"'], tmp_path / "rt")
    fifo = _fifo_allowed()
    for role, rate in (("master", 1000), ("slave", 250)):
        loop = json.loads((out / f"{role}.json").read_text())["loop"]
        # the loops ask for SCHED_FIFO 10 by default and get it where the OS allows
        assert loop["scheduling"] == ("SCHED_FIFO 10" if fifo else "normal"), loop
        assert loop["steps"] == 3 * rate
        assert loop["steps_per_s"] == pytest.approx(rate, rel=0.01)
        # Deadline misses measured on this 2-core machine stay rare (the benchmark
        # reports the figure); a loop that could not hold its rate would miss most.
        assert loop["deadline_miss_ratio"] < 0.05, loop
        t = read_topic_arrays(out / f"{role}.mcap", "/loop")
        assert len(t["step_time"]) == 3 * rate
    s = read_topic_arrays(out / "slave.mcap", "/slave/state")
    assert s["contact"].any(), "the slave reached the wall in real time too"


def _spawn(role: str, overrides: list[str], out: Path, extra_env: dict | None = None,
           prefix: list[str] | None = None) -> subprocess.Popen:
    cmd = [*(prefix or []), sys.executable, "-m", "teleop", role, "--out", str(out), "--quiet"]
    for o in overrides:
        cmd += ["--set", o]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_rt_priority_from_the_scenario_or_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from teleop.common.errors import ConfigError
    from teleop.common.runtime.drivers import rt_priority

    monkeypatch.delenv("TELEOP_RT_PRIORITY", raising=False)
    assert rt_priority(make_scenario()) == 10
    assert rt_priority(make_scenario("scenario.rt_priority=0")) == 0
    monkeypatch.setenv("TELEOP_RT_PRIORITY", "30")
    assert rt_priority(make_scenario("scenario.rt_priority=0")) == 30
    for bad in ("x", "99", "-1"):
        monkeypatch.setenv("TELEOP_RT_PRIORITY", bad)
        with pytest.raises(ConfigError, match="TELEOP_RT_PRIORITY"):
            rt_priority(make_scenario())
    with pytest.raises(ConfigError) as exc:
        make_scenario("scenario.rt_priority=99")
    assert exc.value.key == "scenario.rt_priority"


def test_killed_master_slave_watchdog_holds_and_logs_stay_readable(tmp_path: Path) -> None:
    ov = [*SHORT_PRESS, "scenario.duration=4.0", 'scenario.clock="realtime"',
          *loopback_overrides(free_port(), f"teleop/kill-{uuid.uuid4().hex[:6]}")]
    slave = _spawn("slave", ov, tmp_path)
    master = _spawn("master", ov, tmp_path)
    _wait_for_log(tmp_path / "master.mcap", "/master/state", 2.0)  # pressing the wall by now
    master.send_signal(signal.SIGKILL)
    master.wait(10)
    out, err = slave.communicate(timeout=30)
    assert slave.returncode == 0, err
    # The killed master's log is readable up to its last chunk (< 1 s lost).
    m = read_topic_arrays(tmp_path / "master.mcap", "/master/state")
    assert not is_complete(tmp_path / "master.mcap")
    assert m["t"][-1] > 1.0
    # The slave tripped its watchdog and held still, then ended in order.
    wd = read_topic_arrays(tmp_path / "slave.mcap", "/watchdog")
    trips = wd["t"][wd["event"] == "trip"]
    assert len(trips) == 1
    s = read_topic_arrays(tmp_path / "slave.mcap", "/slave/state")
    assert is_complete(tmp_path / "slave.mcap")
    late = s["t"] > trips[0] + 0.5
    assert late.sum() > 100
    assert np.abs(s["v_s"][late]).max() < 1e-3, "holding: standing still"
    assert np.ptp(s["x_s"][late, 0]) < 1e-3
    assert np.isfinite(s["F_e"]).all()


def _wait_for_log(path: Path, topic: str, t: float, timeout: float = 30.0) -> None:
    """Waits until a running station's log holds ``topic`` up to time ``t`` [s]."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            try:
                cols = read_topic_arrays(path, topic)
                if len(cols.get("t", [])) and cols["t"][-1] >= t:
                    return
            except Exception:  # the file is being written: retry
                pass
        time.sleep(0.2)
    raise AssertionError(f"{path} did not reach t = {t} s on {topic}")


def test_sigterm_closes_session_and_log(tmp_path: Path) -> None:
    ov = [*SHORT_PRESS, "scenario.duration=30.0", 'scenario.clock="realtime"',
          *loopback_overrides(free_port(), f"teleop/term-{uuid.uuid4().hex[:6]}")]
    slave = _spawn("slave", ov, tmp_path)
    master = _spawn("master", ov, tmp_path)
    _wait_for_log(tmp_path / "slave.mcap", "/slave/state", 1.0)
    t0 = time.monotonic()
    for p in (master, slave):
        p.send_signal(signal.SIGTERM)
    for p in (master, slave):
        p.wait(15)
        assert p.returncode == 128 + signal.SIGTERM
    assert time.monotonic() - t0 < 10, "an open Zenoh session would keep the process alive"
    for role in ("master", "slave"):
        assert is_complete(tmp_path / f"{role}.mcap")


NS = ("teleop-m", "teleop-s")
ADDR = ("10.213.77.1", "10.213.77.2")


@pytest.fixture
def namespaces():
    with veth_namespaces(NS, ("tlp-m", "tlp-s"), ADDR):
        yield


def test_two_hosts_in_network_namespaces(namespaces, tmp_path: Path) -> None:
    port = 7461
    ov = [*SHORT_PRESS, "scenario.duration=2.0", 'scenario.clock="lockstep"',
          f'transport.master_listen=["tcp/{ADDR[0]}:{port}"]',
          f'transport.slave_connect=["tcp/{ADDR[0]}:{port}"]',
          'transport.key_prefix="teleop/netns"']
    slave = _spawn("slave", ov, tmp_path, prefix=["ip", "netns", "exec", NS[1]])
    master = _spawn("master", ov, tmp_path, prefix=["ip", "netns", "exec", NS[0]])
    for p in (master, slave):
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
    for role in ("master", "slave"):
        rep = json.loads((tmp_path / f"{role}.json").read_text())
        assert rep["channel"]["delivered"] > 0
    assert messages(tmp_path / "slave.mcap") == messages(_inproc(ov, tmp_path / "ref") / "slave.mcap")


def _inproc(ov: list[str], out: Path) -> Path:
    run_inprocess(make_scenario(*ov), log_dir=out, memory=False)
    return out


@pytest.fixture
def namespace_pair():
    """Two fresh network namespaces joined by a veth pair (names unique to this test
    run, so parallel runs never meet); removed afterwards. Yields (names, addresses)."""
    tag = uuid.uuid4().hex[:6]
    names = (f"tlp-m-{tag}", f"tlp-s-{tag}")
    devs = (f"tv-m{tag}", f"tv-s{tag}")  # interface names: at most 15 characters
    addr = ("10.213.78.1", "10.213.78.2")
    with veth_namespaces(names, devs, addr):
        yield names, addr


#: real-time stations get a larger CPU share than the machine's other work (as a
#: deployment would give them), so that other load does not starve their loops
NICE = ["nice", "-n", "-10"]


def test_one_time_base_across_namespaces_with_a_late_skewed_slave(namespace_pair, tmp_path: Path) -> None:
    """Real time, two hosts (namespaces), the slave started 3 s after the master with its
    clock skewed by +137 ms: the handshake recovers the offset to 1 ms, measured delay is
    injected delay plus 0-5 ms both ways, and both logs share one absolute time axis.

    The delay criterion needs loops that are not starved of CPU; a run whose loops
    missed more than 2 % of their deadlines (other work on the machine) is run once more.
    """
    for attempt in range(2):
        problems = _time_base_run(namespace_pair, tmp_path / f"try{attempt}")
        if not problems:
            return
        loaded = [json.loads((tmp_path / f"try{attempt}" / f"{r}.json").read_text())["loop"]
                  ["deadline_miss_ratio"] > 0.02 for r in ("master", "slave")]
        if not any(loaded):
            break
    raise AssertionError(problems)


def _time_base_run(namespaces: tuple, out: Path) -> list[str]:
    """One run of the time-base test: asserts what holds under any load, returns the
    delay figures that miss their target (load-sensitive)."""
    from _support import validate_log
    from teleop.common.runtime.mcaplog import read_arrays, read_metadata

    (ns_m, ns_s), addr = namespaces
    out.mkdir(parents=True)
    skew_ns = 137_000_000
    port = 7462
    ov = [*SHORT_PRESS, "scenario.duration=2.0", 'scenario.clock="realtime"',
          f'transport.master_listen=["tcp/{addr[0]}:{port}"]', "transport.master_connect=[]",
          "transport.slave_listen=[]", f'transport.slave_connect=["tcp/{addr[0]}:{port}"]',
          'transport.key_prefix="teleop/netns-clock"']
    t_master = time.time_ns()
    master = _spawn("master", ov, out, prefix=["ip", "netns", "exec", ns_m, *NICE])
    time.sleep(3.0)
    t_slave = time.time_ns()
    slave = _spawn("slave", ov, out, prefix=["ip", "netns", "exec", ns_s, *NICE],
                   extra_env={"TELEOP_TEST_CLOCK_SKEW_NS": str(skew_ns)})
    for p in (master, slave):
        _, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
    t_end = time.time_ns()
    reports = {r: json.loads((out / f"{r}.json").read_text()) for r in ("master", "slave")}
    # 1. The offset (slave clock - master clock) recovers the skew within 1 ms, and the
    #    estimate's own bound is below 1 ms too; both stations state the same.
    for r in ("master", "slave"):
        tb = reports[r]["time_base"]
        assert abs(tb["offset_ns"] - skew_ns) < 1_000_000, tb
        assert abs(tb["offset_ns"] - skew_ns) <= tb["uncertainty_ns"] < 1_000_000, tb
        meta = read_metadata(out / f"{r}.mcap")["clock"]
        assert int(meta["offset_ns"]) == tb["offset_ns"] and int(meta["start_ns"]) == tb["start_ns"]
    unc = reports["slave"]["time_base"]["uncertainty_ns"] * 1e-9
    # 2. Absolute log times (Unix ns on the master's clock, the test's clock too: only
    #    the slave is skewed): the first state records of the two logs lie within one
    #    period of each other, after the slave was started, and log_time = start + t.
    logs = {r: read_arrays(out / f"{r}.mcap") for r in ("master", "slave")}
    first = {}
    for r in ("master", "slave"):
        st = logs[r][f"/{r}/state"]
        start = reports[r]["time_base"]["start_ns"]
        np.testing.assert_allclose(st["log_time"] - start * 1e-9, st["t"], atol=1e-6)
        first[r] = st["log_time"][0]
        assert t_slave * 1e-9 < first[r] < t_end * 1e-9
    assert t_master < t_slave
    assert abs(first["master"] - first["slave"]) <= 4e-3  # the slave's period (250 Hz)
    for r in ("master", "slave"):
        validate_log(out / f"{r}.mcap")
    # 3. Measured = injected + transport (+ the receiver's step): never below zero
    #    beyond the uncertainty, and in [0, 5] ms for 99 % of the delivered packets both
    #    ways. A receiver's loop stall (its /loop shows a step started > 1 ms late) at a
    #    packet's arrival or delivery delays that packet, which is the loop's fault,
    #    not the clock's: such packets are left out of the 99 % (at most 20 % of them).
    problems = []
    for r in ("master", "slave"):
        rx = logs[r]["/channel/rx"]
        sel = rx["event"] == "delivered"
        assert sel.sum() > 300
        inj, lat, t_rx = rx["injected_delay"][sel], rx["lateness"][sel], rx["t"][sel]
        excess = rx["measured_delay"][sel] - inj
        assert excess.min() >= -unc, (r, excess.min(), unc)
        loop = logs[r]["/loop"]
        stalled = np.sort(loop["t"][loop["period_error"] > 1e-3])

        def clear(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return np.searchsorted(stalled, b, side="right") == np.searchsorted(stalled, a)

        arrival = t_rx - lat - inj
        calm = clear(arrival - 2e-3, arrival + 1e-3) & clear(t_rx - 2e-3, t_rx + 1e-3)
        inside = (excess[calm] >= 0) & (excess[calm] <= 5e-3)
        figures = (f"{r}: calm {calm.mean():.3f}, inside {inside.mean():.4f}, excess percentiles "
                   f"0/50/99/100 {np.round(np.percentile(excess, [0, 50, 99, 100]) * 1e3, 2)} ms")
        print(figures)
        if calm.mean() < 0.8 or inside.mean() < 0.99:
            problems.append(figures)
    return problems
