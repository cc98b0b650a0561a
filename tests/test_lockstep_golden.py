"""Lockstep logs are bit-for-bit those recorded before the issue-15 speed work.

The digest runs over ``(topic, log_time, data)`` of every MCAP message record, in
file order (not over the file: the demo writes a random port and key prefix into
its metadata). The golden digests in ``tests/data/lockstep_golden.json`` were
recorded before any change to the node, channel, recorder, MCAP log, station or
MPSMC hot paths; regenerate them (``python tests/test_lockstep_golden.py``) only for
a change that is meant to alter results, and say so in its commit.

Runs (default scheme ``llewellyn``, so work on other schemes does not move them):

* ``ideal``: the default scenario (Sec. 4.6 ideal stations), 2 s, in process;
* ``ideal-zenoh``: the same over Zenoh between two processes (``teleop demo --clock
  lockstep --duration 2``): the same digest as in process;
* ``arm``: ``deploy/scenarios/sec4_7_arm.toml`` at 1 kHz both ways, 1.2 s with a
  short approach so the slave reaches the slab (contact), in process;
* ``mpsmc-4dof-3.7``, ``mpsmc-4dof-2lvl``: 400 ticks of the 4-DoF controllers of
  ``benchmarks/bench_mpsmc.py`` on their MuJoCo plant (the arm stations stay on the
  closed-form path; these run the QP cascade on about a third of their ticks): the
  digest of every tick's torque, auxiliary controls and sliding variable.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "data" / "lockstep_golden.json"
ARM = str(ROOT / "deploy" / "scenarios" / "sec4_7_arm.toml")

RUNS: dict[str, tuple[str | None, list[str]]] = {
    "ideal": (None, ["scenario.duration=2.0"]),
    "arm": (ARM, ["scenario.duration=1.2", "master.rate=1000", "slave.rate=1000",
                  "master.operator.start_delay=0.05", "master.operator.approach_time=0.6",
                  "master.operator.depth=0.3"]),
}


def record_digest(path: Path) -> tuple[str, int]:
    """sha256 over (topic, log_time, data) of every message record; and their count."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            h.update(channel.topic.encode() + b"\0" + message.log_time.to_bytes(8, "little")
                     + len(message.data).to_bytes(4, "little") + message.data)
            n += 1
    return h.hexdigest(), n


def mpsmc_digest(name: str) -> list:
    """Digest of 400 closed-loop ticks of a 4-DoF MPSMC (the setups of bench_mpsmc.py)."""
    import numpy as np
    from teleop.common.control.mpsmc import MPSMC, Impedance, MPSMCConfig, OrientationTask, PositionTask, TorqueLimit
    from teleop.common.sim.mpsmc_sim import TARGET, build_controller, get_scenario
    from teleop.common.sim.plants.planar4 import (EE_FRAME, JOINT3_FRAME, Q0, planar4_friction_estimate,
                                                   planar4_model, planar4_plant)

    if name == "mpsmc-4dof-3.7":
        sc = get_scenario("3.7.1-regulation")
        ctrl, t0, _, _ = build_controller(sc, next(v for v in sc.variants if v.name == "mpsmc"))
        ctrl.limits = (TorqueLimit.symmetric(500.0, 4, sliding_share=True),)
        t0.set_reference(TARGET)
    else:
        t0 = PositionTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=2), "xy", name="T0")
        t1 = OrientationTask(EE_FRAME, Impedance(1.0, 4.0, 4.0, dim=1), "z", name="T1")
        t2 = PositionTask(JOINT3_FRAME, Impedance(1.0, 10.0, 10.0, dim=2), "xy", name="T2")
        t0.set_reference(TARGET)
        t1.set_reference(OrientationTask.planar(0.0))
        t2.set_reference([-1.0, 2.5])
        ctrl = MPSMC(planar4_model(), MPSMCConfig(), [t0, [t1, t2]], [TorqueLimit.symmetric(500.0, 4)],
                     friction=planar4_friction_estimate())
    plant = planar4_plant()
    plant.reset(Q0)
    h = hashlib.sha256()
    qp_ticks = 0
    for _ in range(400):
        out = ctrl.step(plant.q, plant.v)
        qp_ticks += out.qp is not None
        for a in (out.tau, out.tau_requested, out.v0, out.v_smc, out.sigma_q):
            h.update(np.ascontiguousarray(a, dtype=float).tobytes())
        h.update(out.status.encode() + ",".join(out.qp_status).encode())
        plant.step(out.tau)
    h.update(np.ascontiguousarray(plant.q, dtype=float).tobytes())
    return [h.hexdigest(), qp_ticks]


MPSMC_RUNS = ("mpsmc-4dof-2lvl", "mpsmc-4dof-3.7")


def inprocess_digests(name: str, out: Path) -> dict[str, list]:
    from teleop.common.runtime.scenario import load_scenario
    from teleop.runner import run_inprocess

    scenario, overrides = RUNS[name]
    run_inprocess(load_scenario(scenario, overrides), log_dir=out, memory=False)
    return {role: list(record_digest(out / f"{role}.mcap")) for role in ("master", "slave")}


def zenoh_digests(out: Path) -> dict[str, list]:
    scenario, overrides = RUNS["ideal"]
    cmd = [sys.executable, "-m", "teleop", "demo", "--clock", "lockstep", "--no-plot", "--out", str(out)]
    for o in overrides:
        cmd += ["--set", o]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    return {role: list(record_digest(out / f"{role}.mcap")) for role in ("master", "slave")}


@pytest.fixture(scope="module")
def golden() -> dict[str, dict[str, list]]:
    return json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("name", sorted(RUNS))
def test_inprocess_lockstep_logs_match_golden(name: str, golden: dict, tmp_path: Path) -> None:
    assert inprocess_digests(name, tmp_path) == golden[name]


@pytest.mark.parametrize("name", MPSMC_RUNS)
def test_mpsmc_ticks_match_golden(name: str, golden: dict) -> None:
    assert mpsmc_digest(name) == golden[name]


def test_fast_and_background_writing_give_the_mcap_writers_bytes(tmp_path: Path) -> None:
    """McapLog's own message appender, and the background writer thread, give the file
    mcap's Writer.add_message gives."""
    import numpy as np
    from teleop.common.runtime.mcaplog import McapLog, read_messages

    files = []
    for fast, background in ((True, False), (False, False), (True, True)):
        path = tmp_path / f"{fast}{background}.mcap"
        with McapLog(path, chunk_size=2048, flush_interval_s=None, metadata={"m": {"k": "v"}},
                     background=background, queue_limit=100) as log:
            assert (log._append is not None) is True
            if not fast:
                log._append = None
            log.add_topic("/a", {"t": "number", "x": "array"})
            log.add_topic("/b", {"t": "number", "s": "string"})
            for k in range(500):  # several chunks; /b out of time order
                log.write("/a", 10 * k, {"t": k * 1e-3, "x": np.arange(3.0) * k})
                if k % 7 == 0:
                    log.write("/b", 10 * k - 5 if k else 3, {"t": k * 1e-3, "s": "e" * (k % 13)})
                if k == 250:
                    log.add_metadata("mid", {"k": str(k)})  # waits for the queue, then in order
        files.append(path.read_bytes())
    assert files[0] == files[1] == files[2]
    assert len(list(read_messages(tmp_path / "TrueTrue.mcap"))) == 500 + 72


def test_background_writer_error_reaches_the_caller(tmp_path: Path) -> None:
    """A failure of the writer thread (here: its file closed under it) is raised by the
    caller's next call, not lost."""
    from teleop.common.runtime.mcaplog import McapLog, McapLogError

    log = McapLog(tmp_path / "x.mcap", chunk_size=256, flush_interval_s=None, background=True)
    log.add_topic("/a", {"t": "number"})
    log._file.close()
    with pytest.raises(McapLogError, match="background writer failed"):
        for k in range(10_000):
            log.write("/a", k, {"t": float(k)})
            if k % 100 == 99:
                log.flush()
    log.close()  # the error was raised once; close() writes no summary onto the failed file
    assert log._file.closed
    with pytest.raises(McapLogError, match="closed"):
        log.write("/a", 0, {"t": 0.0})


def test_zenoh_lockstep_logs_match_golden(golden: dict, tmp_path: Path) -> None:
    assert zenoh_digests(tmp_path) == golden["ideal"]


if __name__ == "__main__":
    res = {}
    for name in sorted(RUNS):
        res[name] = inprocess_digests(name, Path(tempfile.mkdtemp()))
        print(name, res[name])
    for name in MPSMC_RUNS:
        res[name] = mpsmc_digest(name)
        print(name, res[name])
    z = zenoh_digests(Path(tempfile.mkdtemp()))
    print("ideal over zenoh", z, "same as in process:", z == res["ideal"])
    GOLDEN.write_text(json.dumps(res, indent=1) + "\n")
