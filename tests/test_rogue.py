"""A rogue process joins a real run (issue 10): the default Sec. 4.6 scenario in real
time, two station processes over Zenoh, and a third process with its own session on
the master's listen port that sends 1e4 packets of each hostile class on both state
keys (``tests/_rogue.py``). Nothing crashes, hangs or is applied beyond the envelope."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import msgpack
import numpy as np
from _support import make_scenario
from teleop.channel.run_identity import new_run_id
from teleop.common.runtime.mcaplog import is_complete, read_arrays
from teleop.common.runtime.node import StationNode
from teleop.common.scenario.safety import safety_limits
from teleop.demo import free_port, loopback_overrides, run_pair

import teleop.master  # noqa: F401
import teleop.slave  # noqa: F401

PER_CLASS = 10_000
#: the default scenario with a longer hold (16 s instead of 10 s), so that the attack fits
#: in the run on a loaded machine too
DURATION = 16.0
LONGER = [f"scenario.duration={DURATION}", "master.operator.hold_time=11.0"]
ROGUE = Path(__file__).with_name("_rogue.py")


def previous_run_packets(path: Path) -> None:
    """Genuine packets of another run (its own run id) of the same scenario."""
    sc = make_scenario(*LONGER)
    out: dict[str, list[bytes]] = {"master": [], "slave": []}
    run_id = new_run_id()
    for role, steps in (("master", 3000), ("slave", 750)):
        node = StationNode(role, sc, send=out[role].append, schedule="stamp", run_id=run_id)
        node.publish()
        for _ in range(steps):
            node.step()
        node.close()
    path.write_bytes(msgpack.packb(out))


def test_rogue_process_cannot_crash_lock_out_or_steer_a_real_run(tmp_path: Path) -> None:
    previous = tmp_path / "previous.msgpack"
    previous_run_packets(previous)
    sc = make_scenario(*LONGER)
    safe = safety_limits(sc)
    port = free_port()
    prefix = f"teleop/rogue-{uuid.uuid4().hex[:8]}"
    limits = {"workspace": safe.workspace, "velocity": safe.velocity, "force": safe.force}
    rogue = subprocess.Popen(
        [sys.executable, str(ROGUE), "--port", str(port), "--prefix", prefix, "--per-class", str(PER_CLASS),
         "--previous", str(previous), "--limits", json.dumps(limits), "--rate", "25000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    out = tmp_path / "run"
    try:
        rc_m, rc_s, text = run_pair(None, ['scenario.clock="realtime"', *LONGER, *loopback_overrides(port, prefix)],
                                    out, timeout_s=120.0)
        r_out, r_err = rogue.communicate(timeout=60)
    finally:
        if rogue.poll() is None:
            rogue.kill()
            rogue.wait()
    assert rc_m == 0 and rc_s == 0, text
    report = json.loads(r_out.strip().splitlines()[-1])
    assert "error" not in report, (report, r_err)
    windows = report["windows"]
    assert set(windows) == {"random", "malformed", "replay_same", "replay_previous", "future", "stamps", "forged"}
    assert windows["forged"][1] < DURATION - 2.0, f"the attack outlasted the run: {report}"
    for role in ("master", "slave"):
        assert is_complete(out / f"{role}.mcap"), role
    rep = {role: json.loads((out / f"{role}.json").read_text()) for role in ("master", "slave")}
    for role, r in rep.items():
        ch = r["channel"]
        why = ch["rejected_by_reason"]
        # every class arrived: 7 x 1e4 packets on top of the genuine ones (the real-time
        # receive ring drops the oldest when a stalled station falls 2048 behind: 0.8)
        assert ch["received"] >= 0.8 * 7 * PER_CLASS, (role, ch)
        assert why.get("run", 0) >= 0.8 * PER_CLASS, (role, why)              # previous run
        assert why.get("decode", 0) >= 0.8 * PER_CLASS, (role, why)           # random bytes (+ malformed)
        window = sum(why.get(k, 0) for k in ("future", "horizon", "step", "stamp", "stale", "envelope"))
        assert window >= 0.8 * 2 * PER_CLASS, (role, why)                     # far-future seqs, stamps
        # the jumps to the edge of the limits (a quarter of the forged class; the others
        # may go first as duplicates, stale or future when the rogue's capture lags)
        assert why.get("jump", 0) > 0 and why.get("jump", 0) + why.get("bound", 0) \
            + why.get("workspace", 0) >= PER_CLASS // 20, (role, why)
        assert ch["duplicate"] + why.get("stale", 0) >= PER_CLASS // 2, (role, ch)  # same-run replays
        assert why.get("error", 0) == 0, (role, why)                          # nothing unexpected raised
        assert ch["delivered"] > 0.4 * 250 * DURATION, json.dumps({role: r}, indent=1)  # 98 % undisturbed
    logs = {role: read_arrays(out / f"{role}.mcap", [f"/{role}/state", "/channel/rx"]) for role in ("master", "slave")}
    s, m = logs["slave"]["/slave/state"], logs["master"]["/master/state"]
    # the envelope: contact force and rendered feedback under 20 N (a genuine run: 7.4 N)
    assert np.abs(s["F_e"]).max() < 20.0, np.abs(s["F_e"]).max()
    assert np.abs(m["F_fb"]).max() < 20.0, np.abs(m["F_fb"]).max()
    assert np.abs(s["x_ref"]).max() <= safe.workspace + 1e-9
    assert s["contact"].any()  # the genuine press went on
    # genuine traffic resumes at once after each attack: deliveries never pause long
    for role in ("master", "slave"):
        rx = logs[role]["/channel/rx"]
        t = rx["t"][rx["event"] == "delivered"]
        assert t[0] < 1.0 and t[-1] > DURATION - 0.5, (role, t[0], t[-1])
        gap = float(np.diff(t).max())
        assert gap < 1.0, f"{role}: deliveries paused for {gap:.3f} s"


def test_a_stranger_with_another_scenario_is_ignored_and_the_right_peer_found(tmp_path: Path) -> None:
    """A ``hello`` with another fingerprint no longer aborts the master: the stranger
    gives up after its own start-up timeout, and the right slave then runs with it."""
    ov = [*loopback_overrides(free_port(), f"teleop/stranger-{uuid.uuid4().hex[:6]}"),
          "scenario.duration=1.0", 'scenario.clock="lockstep"', "transport.startup_timeout=120.0"]

    def spawn(role: str, extra: list[str], out: Path) -> subprocess.Popen:
        args = [sys.executable, "-m", "teleop", role, "--out", str(out)]
        for o in ov + extra:
            args += ["--set", o]
        return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    master = spawn("master", [], tmp_path / "run")
    stranger = spawn("slave", ["scenario.seed=99", "transport.startup_timeout=3.0"], tmp_path / "stranger")
    _, err = stranger.communicate(timeout=120)
    assert stranger.returncode == 1 and "non-matching hellos ignored" in err, err
    assert master.poll() is None, "the master must still be waiting"
    slave = spawn("slave", [], tmp_path / "run")
    s_out, s_err = slave.communicate(timeout=120)
    m_out, m_err = master.communicate(timeout=120)
    assert master.returncode == 0 and slave.returncode == 0, m_err + s_err
    assert "ignored a hello" in m_err
    reports = [json.loads((tmp_path / "run" / f"{r}.json").read_text()) for r in ("master", "slave")]
    assert reports[0]["run_id"] == reports[1]["run_id"]
    assert reports[0]["hellos_ignored"] > 0 and reports[1]["hellos_ignored"] == 0
