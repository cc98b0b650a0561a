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

**One numeric platform.** Bit-for-bit equality is only defined on one set of machine
kernels: numpy, OpenBLAS and PIQP pick their SIMD code at run time from the CPU, and an
AVX-512 machine rounds ``exp``, BLAS products and PIQP's factorisations differently
from an AVX2 one (the digests first recorded on an AVX-512 machine did not reproduce on
an AVX2 AMD EPYC with the same code and libraries). Every run here therefore executes
in a child process pinned to the x86-64-v3 kernels (AVX2 + FMA), which every such
machine has (:data:`PIN_ENV` and :func:`_pin_piqp`); the golden file records that pin.
A machine without them fails with a message saying so, not with a digest mismatch.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "data" / "lockstep_golden.json"
ARM = str(ROOT / "deploy" / "scenarios" / "sec4_7_arm.toml")

#: Run-time dispatch pinned to x86-64-v3 (AVX2 + FMA): numpy's dispatch targets above
#: it are disabled, both OpenBLAS builds (numpy's and scipy's) use their Haswell
#: kernels, and single-threaded BLAS keeps the summation order fixed.
PIN_ENV = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
    "OPENBLAS_CORETYPE": "Haswell",
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
}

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


def _pin_piqp() -> None:
    """Makes ``import piqp`` load its AVX2 build on any x86-64-v3 machine (its
    ``__init__`` picks the AVX-512 build where the CPU has it): the instruction-set probe
    it consults is answered before piqp is imported. Call before anything imports piqp."""
    assert "piqp" not in sys.modules, "piqp was imported before the pin"
    from numpy._core._multiarray_umath import __cpu_features__

    if not __cpu_features__.get("X86_V3"):
        raise SystemExit("the golden digests were recorded on the x86-64-v3 (AVX2 + FMA) kernels, "
                         "which this CPU cannot run: they cannot be checked here")
    sys.modules["piqp.instruction_set"] = types.SimpleNamespace(avx512f=False, avx2=True)


def platform() -> dict:
    """What the pinned runs depend on: the pin, and the dispatch targets numpy uses."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return {"pin": PIN_ENV, "piqp": "avx2",
            "numpy_dispatch": [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]}


def mpsmc_digest(name: str) -> list:
    """Digest of 400 closed-loop ticks of a 4-DoF MPSMC (the setups of bench_mpsmc.py)."""
    import numpy as np
    from teleop.common.control.mpsmc import TorqueLimit
    from teleop.common.sim.mpsmc_sim import TARGET, build_controller, get_scenario, two_level_controller
    from teleop.common.sim.plants.planar4 import Q0, planar4_plant

    if name == "mpsmc-4dof-3.7":
        sc = get_scenario("3.7.1-regulation")
        ctrl, t0, _, _ = build_controller(sc, next(v for v in sc.variants if v.name == "mpsmc"))
        ctrl.limits = (TorqueLimit.symmetric(500.0, 4, sliding_share=True),)
        t0.set_reference(TARGET)
    else:
        ctrl = two_level_controller()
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


def digest(name: str, out: Path) -> object:
    """The digest of run ``name`` (``"ideal-zenoh"``, a key of :data:`RUNS` or of
    :data:`MPSMC_RUNS`) in this process; call only under the pin (:func:`pinned`)."""
    if name == "ideal-zenoh":
        return zenoh_digests(out)
    if name in RUNS:
        return inprocess_digests(name, out)
    return mpsmc_digest(name)


def pinned(name: str, out: Path) -> dict:
    """Runs :func:`digest` in a child process on the pinned platform; returns
    ``{"platform": ..., "digest": ...}``."""
    env = dict(os.environ, **PIN_ENV)
    p = subprocess.run([sys.executable, __file__, "--digest", name, str(out)], capture_output=True,
                       text=True, timeout=300, env=env, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-4000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text())


def _check(name: str, golden: dict, out: Path) -> None:
    got = pinned(name, out)
    assert got["platform"] == golden["platform"], (
        "this machine cannot run the pinned x86-64-v3 kernels the digests were recorded on: "
        f"{got['platform']} vs {golden['platform']}")
    assert got["digest"] == golden["digests"]["ideal" if name == "ideal-zenoh" else name]


@pytest.mark.parametrize("name", sorted(RUNS))
def test_inprocess_lockstep_logs_match_golden(name: str, golden: dict, tmp_path: Path) -> None:
    _check(name, golden, tmp_path)


@pytest.mark.parametrize("name", MPSMC_RUNS)
def test_mpsmc_ticks_match_golden(name: str, golden: dict, tmp_path: Path) -> None:
    _check(name, golden, tmp_path)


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
    """Over Zenoh between two processes: the in-process run's digest."""
    _check("ideal-zenoh", golden, tmp_path)


def test_the_pin_reaches_piqp() -> None:
    """Under the pin piqp runs its AVX2 build: its namespace is that build's module's
    (``piqp/__init__`` copies the chosen module's globals, ``__name__`` included)."""
    code = ("import sys; sys.path.insert(0, %r); import test_lockstep_golden as g; g._pin_piqp(); "
            "import piqp; print(type(sys.modules['piqp.instruction_set']).__name__, piqp.__name__)"
            % str(Path(__file__).parent))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, **PIN_ENV))
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["SimpleNamespace", "piqp.piqp_python_avx2"]


def _main(argv: list[str]) -> None:
    """``--digest NAME OUT``: one pinned run (the tests call this); ``--record``:
    re-record every digest on the pinned platform, only for a change meant to alter
    results (say so in its commit)."""
    if argv[:1] == ["--digest"]:
        _pin_piqp()
        res = digest(argv[1], Path(argv[2]))
        print(json.dumps({"platform": platform(), "digest": res}))
        return
    if argv[:1] != ["--record"]:
        raise SystemExit("usage: test_lockstep_golden.py --record | --digest NAME OUT")
    digests, plat = {}, None
    for name in [*sorted(RUNS), *MPSMC_RUNS, "ideal-zenoh"]:
        got = pinned(name, Path(tempfile.mkdtemp()))
        plat = plat or got["platform"]
        assert got["platform"] == plat
        print(name, got["digest"])
        if name == "ideal-zenoh":
            assert got["digest"] == digests["ideal"], "over Zenoh differs from in process"
        else:
            digests[name] = got["digest"]
    GOLDEN.write_text(json.dumps({"platform": plat, "digests": digests}, indent=1) + "\n")


if __name__ == "__main__":
    _main(sys.argv[1:])
