"""The ``arm`` stations: MPSMC-driven 7-DoF pandas in MuJoCo (thesis Secs. 4.2-4.3, 4.7).

Every run here uses ``deploy/scenarios/sec4_7_arm.toml`` (Mm = Ms = 3 kg, Dm = Ds =
10 Ns/m, Km = 0, Ks = 8.33 N/m, tau = 0.3464 s, kp = kf = 1, variable 20-200 ms delay
each way, Ts = 4 ms, 20 % inertial model error, unmodelled joint friction, a slab
with Ke = 1000 N/m at x = 5 cm). Numbers in comments were measured on this 2-core
machine (seed 1); the tolerances state what each test accepts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from teleop.common.analysis.impedance_id import identify_impedance
from teleop.common.analysis.metrics import run_metrics
from teleop.common.errors import ConfigError
from teleop.common.runtime.mcaplog import read_arrays, read_messages
from teleop.common.runtime.scenario import load_scenario
from teleop.master.station import MASTER_STATIONS, make_master_station
from teleop.plot import build_figure, load_log
from teleop.runner import run_inprocess
from teleop.slave.station import SLAVE_STATIONS, make_slave_station

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = str(ROOT / "deploy" / "scenarios" / "sec4_7_arm.toml")
TS = 0.004
#: broadband free motion of all three axes (minimum-jerk segments of 0.5-0.7 s):
#: a single sinusoid would make the mass and the stiffness indistinguishable
WAYPOINTS = ("[[0,0,0,0],[0.3,0,0,0],[0.9,0.05,-0.03,0.02],[1.5,-0.02,0.04,-0.03],"
             "[2.0,0.04,0.01,0.04],[2.7,-0.03,-0.04,0.0],[3.2,0.0,0.02,-0.03],[3.8,0,0,0]]")
X3 = ["impedance.Ms=9.0", "impedance.Ds=30.0", "impedance.Ks=24.99"]


def scenario(*overrides: str):
    return load_scenario(SCENARIO, list(overrides))


def statuses(run) -> Counter:
    return Counter(run.master.recorder.columns("/arm")["status"]) + Counter(run.slave.recorder.columns("/arm")["status"])


# ---------------------------------------------------------------------------- config
def test_registered_and_configuration_errors_name_the_key() -> None:
    assert MASTER_STATIONS["arm"].__name__ == "ArmMaster" and SLAVE_STATIONS["arm"].__name__ == "ArmSlave"
    sc = scenario()
    assert (sc.master.rate, sc.slave.rate, sc.master.substep) == (250, 250, 5e-4)
    # an arm scenario without explicit rates gets the arm defaults (250 Hz, 0.5 ms)
    bare = load_scenario(None, ['master.kind="arm"', 'slave.kind="arm"', "scenario.dof=3"])
    assert (bare.master.rate, bare.slave.rate, bare.slave.substep) == (250, 250, 5e-4)
    cases = [
        (["scenario.dof=1", "slave.environment.axis=0"], "scenario.dof"),
        (["master.substep=4e-3"], "master.substep"),            # divides 4 ms but too coarse
        (["master.options.stiffness=3"], "master.options.stiffness"),
        (["master.options.model_error=1.5"], "master.options.model_error"),
        (['master.options.controller="pid"'], "master.options.controller"),
        (["master.options.k1=[1,2,3]"], "master.options.k1"),
        (["master.operator.mass=0.5"], "master.operator.mass"),
    ]
    for overrides, key in cases:
        with pytest.raises(ConfigError) as exc:
            make_master_station(scenario(*overrides))
        assert exc.value.key == key, (overrides, exc.value)
    with pytest.raises(ConfigError) as exc:
        make_slave_station(scenario("slave.options.actuation_delay=-1"))
    assert exc.value.key == "slave.options.actuation_delay"
    # a physics step that does not divide the period fails before any station is built
    with pytest.raises(ConfigError) as exc:
        scenario("slave.substep=3e-4")
    assert exc.value.key == "slave.substep"


def test_same_seed_same_run_other_seed_other_model() -> None:
    a = run_inprocess(scenario("scenario.duration=0.6", "master.operator.start_delay=0.1"))
    b = run_inprocess(scenario("scenario.duration=0.6", "master.operator.start_delay=0.1"))
    c = run_inprocess(scenario("scenario.duration=0.6", "master.operator.start_delay=0.1", "scenario.seed=2"))
    ta, tb, tc = (r.slave.recorder.columns("/arm")["tau"] for r in (a, b, c))
    assert np.array_equal(ta, tb)
    # another seed draws another 20 % model error: other torques for the same motion
    assert np.max(np.abs(ta - tc)) > 0.05


# ------------------------------------------------------------ apparent impedance
def _identify(controller: str) -> dict[str, object]:
    ctl = [f'master.options.controller="{controller}"', f'slave.options.controller="{controller}"']
    free = scenario(*ctl, "scenario.duration=4.0", 'slave.environment.kind="none"',
                    'master.operator.script="waypoints"', f"master.operator.waypoints={WAYPOINTS}")
    press = scenario(*ctl, "scenario.duration=6.0", "master.operator.start_delay=0.3",
                     "master.operator.approach_time=2.0")
    runs = [run_inprocess(free), run_inprocess(press)]
    out: dict[str, object] = {"statuses": sum((statuses(r) for r in runs), Counter())}
    for role in ("master", "slave"):
        out[role] = identify_impedance([getattr(r, role).recorder.columns("/arm") for r in runs], TS)
    out["slave_end"] = runs[1].slave.recorder.columns("/slave/state")["x_s"][-1]
    return out


@pytest.fixture(scope="module")
def identified() -> dict[str, dict[str, object]]:
    return {c: _identify(c) for c in ("mpsmc", "impedance")}


def test_mpsmc_enforces_the_requested_impedances_despite_model_error(identified) -> None:
    ident = identified["mpsmc"]
    assert set(ident["statuses"]) == {"ok"}, ident["statuses"]
    m, s = ident["master"], ident["slave"]
    # measured: master M 2.98 kg, D 9.72 Ns/m, K -0.02 N/m (residual 0.16 N of 1.44 N rms);
    #           slave  M 2.84 kg, D 9.88 Ns/m, K 8.29 N/m (residual 0.16 N of 0.86 N rms).
    # Tolerance: 10 % on every non-zero parameter, |K_m| < 0.5 N/m (6 % of K_s).
    em, es = m.errors(3.0, 10.0, 0.0), s.errors(3.0, 10.0, 8.33)
    assert em["M"] < 0.10 and em["D"] < 0.10 and abs(m.K) < 0.5, m
    assert es["M"] < 0.10 and es["D"] < 0.10 and es["K"] < 0.10, s
    assert m.residual_rms < 0.2 * m.force_rms and s.residual_rms < 0.3 * s.force_rms


def test_plain_impedance_control_misses_by_much_more(identified) -> None:
    good, bad = identified["mpsmc"], identified["impedance"]
    # measured (same runs, no sliding mode): master M 3.62, D 34.8 (+250 %), K -0.5;
    # slave M 2.01 (-33 %), D 0.33 (-97 %), K 3.70 (-56 %), residuals 2.6 and 3.1 N: the
    # unmodelled friction and the 20 % gravity error are not rejected (the slave also
    # sags 0.27 m in y and rises 0.56 m in z off its reference).
    for role, want in (("master", (3.0, 10.0, 0.0)), ("slave", (3.0, 10.0, 8.33))):
        worst_bad = max(v for k, v in bad[role].errors(*want).items() if want["MDK".index(k)])
        worst_good = max(v for k, v in good[role].errors(*want).items() if want["MDK".index(k)])
        assert worst_bad > 0.3 and worst_bad > 5 * worst_good, (role, bad[role], good[role])
        assert bad[role].residual_rms > 5 * good[role].residual_rms
    assert np.linalg.norm(bad["slave_end"][1:]) > 0.1 > np.linalg.norm(good["slave_end"][1:])


def _free_master(*overrides: str):
    sc = scenario("scenario.duration=4.0", 'slave.environment.kind="none"', 'master.operator.script="waypoints"',
                  f"master.operator.waypoints={WAYPOINTS}", *overrides)
    r = run_inprocess(sc)
    arm = r.master.recorder.columns("/arm")
    return identify_impedance([arm], TS), Counter(arm["status"])


def test_actuation_delay_and_fir_are_compensated_by_the_d_step_prediction() -> None:
    fir = ["master.options.actuation_delay=2", "master.options.torque_fir=[0.25,0.25,0.25,0.25]"]
    predicted, st = _free_master(*fir)  # d = 2 + round(1.5) = 4 steps (3.72)-(3.77)
    blind, _ = _free_master(*fir, "master.options.predict=false")
    # measured (free motion only, so K is poorly determined and not compared): with the
    # prediction M 2.86 kg, residual 0.49 N; without it M 0.38 kg, residual 1.0 N; no
    # delay: M 2.90 kg, residual 0.22 N
    assert set(st) == {"ok"}
    assert abs(predicted.M - 3.0) < 0.3 and abs(blind.M - 3.0) > 1.5, (predicted, blind)
    assert predicted.residual_rms < 0.6 * blind.residual_rms


def test_momentum_observer_measures_the_contact_force_with_an_exact_model() -> None:
    sc = scenario("scenario.duration=6.0", "master.operator.start_delay=0.3", "master.operator.approach_time=2.0",
                  'slave.options.force_sensor="observer"', "slave.options.model_error=0.0",
                  "slave.options.friction_viscous=0.0", "slave.options.friction_coulomb=0.0")
    s = run_inprocess(sc).slave.recorder.columns("/slave/state")
    delta = s["x_s"][:, 0] - 0.05
    true = np.where(delta > 0, 1000.0 * delta, 0.0)
    hold = (s["t"] > 4.0) & (s["t"] < 5.8)
    # measured: 1.17 N read for 1.19 N true in the hold, 0.01 N rms on the other axes
    # (with the 20 % model error it reads the sliding mode's compensation as force, see
    # teleop.common.stations.arm.MomentumObserver)
    assert true[hold].mean() > 1.0
    assert s["F_e"][hold, 0].mean() == pytest.approx(true[hold].mean(), rel=0.05)
    assert np.sqrt(np.mean(s["F_e"][:, 1:] ** 2)) < 0.05


# -------------------------------------------------------------- Sec. 4.7 in lockstep
@pytest.fixture(scope="module")
def sec47(tmp_path_factory) -> dict[str, object]:
    logs = tmp_path_factory.mktemp("sec47")
    nominal = scenario()
    x3 = scenario(*X3, "scenario.allow_unstable=true")
    out: dict[str, object] = {"logs": logs}
    for name, sc in (("nominal", nominal), ("x3", x3)):
        r = run_inprocess(sc, log_dir=logs / name if name == "nominal" else None)
        m, s = r.master.recorder.columns("/master/state"), r.slave.recorder.columns("/slave/state")
        t, F = s["t"], s["F_e"][:, 0]
        first = int(np.argmax(s["contact"]))
        late = (t > 8.0) & (t < 10.5)
        out[name] = {"metrics": run_metrics(sc, m, s), "statuses": statuses(r),
                     "late_force_std": float(F[late].std()),
                     "approach_tracking_rms": float(np.sqrt(np.mean((s["x_s"] - s["x_ref"])[:first] ** 2))),
                     "delays": r.slave.recorder.columns("/channel/rx")["injected_delay"]}
    ideal = scenario('master.kind="ideal"', 'slave.kind="ideal"', "slave.substep=5e-5",
                     "master.options={}", "slave.options={}")  # the ideal kind takes no options
    ri = run_inprocess(ideal)
    out["ideal"] = run_metrics(ideal, ri.master.recorder.columns("/master/state"),
                               ri.slave.recorder.columns("/slave/state"))
    return out


def test_sec4_7_nominal_tuning_holds_a_stable_contact_and_tracks_in_free_motion(sec47) -> None:
    nom = sec47["nominal"]
    mt = nom["metrics"]
    assert set(nom["statuses"]) == {"ok"}, nom["statuses"]
    d = nom["delays"]
    assert 0.02 <= np.nanmin(d) and np.nanmax(d) <= 0.2 and np.nanmax(d) > 0.15  # 20-200 ms, variable
    # measured: 0 contact losses, force envelope 0.19 in the hold window, hold force 1.14 N
    # (= Ks x~ with x~ = 0.137 m), free-motion tracking 28.5 mm rms (mostly after the
    # release, when the soft Ks pulls the slave back from the slab), 0.74 mm rms before
    # the first contact, drift 25 mm; the ideal stations of the same scenario: envelope
    # 0.06, 1.14 N, 28.5 mm, drift 25 mm
    assert mt["stable"] and mt["contact_losses"] == 0 and mt["force_envelope"] < 0.5, mt
    assert mt["hold_force_mean"] == pytest.approx(sec47["ideal"]["hold_force_mean"], rel=0.05)
    assert mt["free_motion_tracking_rms"] < 1.3 * sec47["ideal"]["free_motion_tracking_rms"]
    assert nom["approach_tracking_rms"] < 0.003
    assert mt["drift"] < 0.05  # back near the start at the end, like the master


def test_sec4_7_slave_impedance_times_3_oscillates(sec47) -> None:
    # the start-up check refuses the x3 tuning (tau_c = 0.52 s > tau = 0.3464 s) ...
    with pytest.raises(ConfigError, match="allow_unstable"):
        scenario(*X3)
    # ... and, allowed explicitly, it oscillates: measured 5 contact losses, envelope 5.5,
    # force std 5.3 N over 8-10.5 s against 0.004 N for the nominal tuning
    x3, nom = sec47["x3"], sec47["nominal"]
    assert not x3["metrics"]["stable"]
    assert x3["metrics"]["contact_losses"] >= 2 or x3["metrics"]["force_envelope"] > 1.0, x3["metrics"]
    assert x3["late_force_std"] > 50 * max(nom["late_force_std"], 1e-3)
    assert "fallback" not in x3["statuses"]


def test_plot_of_arm_logs_has_the_fig_4_7_and_4_8_panels(sec47) -> None:
    logs = sec47["logs"] / "nominal"
    arm = read_arrays(logs / "slave.mcap", ["/arm"])["/arm"]
    assert arm["q"].shape[1] == 7 and arm["tau_applied"].shape[1] == 7 and len(arm["status"]) == 3250
    fig = build_figure([load_log(logs / "master.mcap"), load_log(logs / "slave.mcap")], joint=3)
    axes = fig.axes
    assert len(axes) == 4  # positions, forces (Fig. 4.7), joint-4 torques and aux. controls (4.8)
    assert len(axes[2].get_lines()) == 2 and len(axes[3].get_lines()) == 2
    assert "joint 4" in axes[2].get_ylabel()


# --------------------------------------------------------- two processes, real time
def test_two_processes_over_zenoh_in_real_time_at_250_hz(station_pair, tmp_path: Path) -> None:
    # Bound: fewer than 5 % of the steps miss their deadline. Measured on a quiet machine:
    # 1-2 misses in 2000 steps (step p50 1.5 ms, p99 2.7 ms of the 4 ms period); 16-19 %
    # while another session's test suite kept both cores busy, so a run over the bound
    # is repeated once and both runs are reported (see benchmarks/bench_arm.py).
    tries = []
    for attempt in range(2):
        load = os.getloadavg()[0]
        out = station_pair(["scenario.duration=4.0", 'scenario.clock="realtime"'], tmp_path / f"rt{attempt}",
                           scenario_path=SCENARIO, timeout_s=120.0)
        loops = {role: json.loads((out / f"{role}.json").read_text())["loop"] for role in ("master", "slave")}
        tries.append((load, {r: (lp["deadline_misses"], lp["step_time_p99_s"]) for r, lp in loops.items()}))
        if all(lp["deadline_miss_ratio"] < 0.05 for lp in loops.values()):
            break
    for role in ("master", "slave"):
        loop = loops[role]
        assert loop["steps"] == 1000 and loop["steps_per_s"] == pytest.approx(250, rel=0.01)
        assert loop["deadline_miss_ratio"] < 0.05, f"load average, (misses, p99 step) per try: {tries}"
        logs = read_arrays(out / f"{role}.mcap", ["/arm", "/loop/arm"])
        st = Counter(logs["/arm"]["status"])
        assert st.get("fallback", 0) == 0 and st.get("relaxed", 0) == 0 and sum(st.values()) == 1000, st
        assert len(logs["/loop/arm"]["control"]) == 1000  # wall-clock topic, real time only
    s = read_arrays(out / "slave.mcap", ["/slave/state"])["/slave/state"]
    assert s["contact"].any(), "the slave reached the slab in real time"


def test_two_processes_over_zenoh_in_lockstep_log_what_the_in_process_run_logs(station_pair, tmp_path: Path) -> None:
    ov = ["scenario.duration=1.0", 'scenario.clock="lockstep"', "master.operator.start_delay=0.1"]
    out = station_pair(ov, tmp_path / "zenoh", scenario_path=SCENARIO)
    run_inprocess(scenario(*ov), log_dir=tmp_path / "inproc", memory=False)
    for role in ("master", "slave"):
        a, b = (read_messages(d / f"{role}.mcap") for d in (out, tmp_path / "inproc"))
        a = [(m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True)) for m in a]
        b = [(m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True)) for m in b]
        assert len(a) > 500 and a == b, role
        assert sum(t == "/arm" for t, _, _ in a) == 250


# ------------------------------------------------------------------------ viewing
def test_offscreen_frames_or_a_plain_message(tmp_path: Path) -> None:
    code = f"""
import os
from teleop.common.runtime.scenario import load_scenario
from teleop.slave.station import make_slave_station
from teleop.channel.schemes.base import SlaveReference
import numpy as np
sc = load_scenario({SCENARIO!r}, ['slave.options.render_dir="{tmp_path}"', 'slave.options.render_fps=50',
                    'slave.options.render_size=[160, 120]', 'slave.options.viewer=true'])
st = make_slave_station(sc)
z = np.zeros(3)
for k in range(25):
    st.step(k * 0.004, 0.004, SlaveReference(z, z, z, z), 0.0)
print(os.environ.get("MUJOCO_GL", ""), "|", st.core.view.status)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    p = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    gl, status = p.stdout.strip().splitlines()[-1].split(" | ")
    assert gl == "egl"  # chosen by the station itself on a headless machine
    assert "viewer: no display" in status
    frames = sorted(tmp_path.glob("slave_*.png"))
    if "unavailable" in status:
        pytest.skip(f"no offscreen OpenGL here: {status}")
    # measured: EGL (Mesa) renders here; 25 ticks at 250 Hz with 50 fps -> 5 frames
    assert len(frames) == 5 and frames[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
