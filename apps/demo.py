"""``teleop demo``: master and slave as two processes on loopback, then a summary.

Runs the default scenario (thesis Sec. 4.6: Mm = Ms = 0.2 kg, Dm = 20, Ds = 6,
Ks = 40, tau = 0.0189 s, variable 20-200 ms delay each way, a wall at 0.1 m with
Ke = 6000 N/m, the operator pressing into it and holding), or the one given, in real
time by default; ``--station arm`` runs the 7-DoF MPSMC arms of Sec. 4.7 instead
(``deploy/scenarios/sec4_7_arm.toml``). Each station is its own ``teleop master`` /
``teleop slave`` process with its own Zenoh session (peer mode on a free loopback
port, multicast scouting off). ``--out DIR`` receives ``master.mcap``, ``slave.mcap``, the
stations' reports, ``summary.json`` and ``plot.png``.

A hands-on experiment file (tables ``[assist]``/``[experiment]``, thesis Sec. 6.4:
``deploy/scenarios/sec6_4_assist.toml``) is no teleoperation: ``teleop demo -s FILE``
runs it in this process as ``teleop intent assist`` does (one implementation,
:func:`teleop.common.stations.hands_on_experiment.run_experiment`), lockstep unless
``--clock realtime``, and writes ``summary.json`` with the ``assistance`` block, subject
0's logs and Figs. 6.10-6.13.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
from teleop.common.errors import TeleopError
from teleop.common.runtime.scenario import load_scenario

__all__ = ["Interrupted", "add_arguments", "free_port", "run", "run_pair"]


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", "-s", metavar="FILE", help="TOML scenario (default: built-in Sec. 4.6)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (repeatable)")
    p.add_argument("--out", "-o", metavar="DIR", default="out/demo", help="output directory (default: out/demo)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None,
                   help="wall-clock loops (default) or deterministic lockstep (a hands-on "
                        "experiment file, Sec. 6.4: lockstep by default)")
    p.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    p.add_argument("--station", choices=("ideal", "arm"), default=None,
                   help="station kind of both ends: 'arm' runs the MPSMC-driven 7-DoF arms of "
                        "thesis Sec. 4.7 (default scenario: deploy/scenarios/sec4_7_arm.toml)")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="Foxglove live view: the master's WebSocket server on PORT, the slave's on "
                        "PORT+1 (default host 127.0.0.1; port 0: free ones)")


#: the scenario ``--station arm`` runs when no ``--scenario`` is given (thesis Sec. 4.7)
ARM_SCENARIO = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "sec4_7_arm.toml"


def station_overrides(station: str | None) -> list[str]:
    """Overrides of ``--station``: both kinds (``arm`` also needs ``scenario.dof = 3``)."""
    if station is None:
        return []
    out = [f'master.kind="{station}"', f'slave.kind="{station}"']
    if station == "ideal":  # the ideal kind takes no options (an arm scenario's are dropped)
        out += ["master.options={}", "slave.options={}"]
    return out + (["scenario.dof=3"] if station == "arm" else [])


def loopback_overrides(port: int, prefix: str) -> list[str]:
    """Overrides putting both stations on ``tcp/127.0.0.1:port`` under ``prefix``."""
    ep = f'["tcp/127.0.0.1:{port}"]'
    return [f"transport.master_listen={ep}", "transport.master_connect=[]",
            "transport.slave_listen=[]", f"transport.slave_connect={ep}",
            f'transport.key_prefix="{prefix}"', 'transport.mode="peer"', 'transport.zenoh_config=""',
            "transport.tls={}"]


class Interrupted(TeleopError):
    """The demo was stopped by a signal; both stations were stopped through their own
    clean shutdown first (logs complete, sessions closed).

    Attributes:
        signum: the signal (``SIGINT``/``SIGTERM``); the exit code is ``128 + signum``.
    """

    def __init__(self, signum: int, text: str) -> None:
        self.signum = signum
        self.text = text
        super().__init__(f"interrupted by {signal.Signals(signum).name}")


def _parent_death_signal() -> Callable[[], None] | None:
    """A pre-exec hook (Linux): the child gets SIGTERM when the parent dies, even by
    SIGKILL, so a station never outlives its demo (it then shuts down cleanly). libc's
    ``prctl`` is looked up here, in the parent: the hook itself only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    PR_SET_PDEATHSIG = 1

    def hook() -> None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)

    return hook


#: wall time the stations get to shut down cleanly after a signal [s] (then SIGKILL)
SHUTDOWN_GRACE_S = 20.0


def run_pair(scenario_path: str | None, overrides: list[str], out: Path, *, timeout_s: float,
             quiet: bool = True, live: dict[str, str] | None = None,
             env: dict[str, str] | None = None) -> tuple[int, int, str]:
    """Starts slave and master processes and waits for both (``env``: variables set for
    them on top of this process's environment).

    SIGINT or SIGTERM to this process is passed once to both stations (each in its own
    session, so a terminal's Ctrl-C reaches them only through here): each closes its
    log and its Zenoh session and exits; then :class:`Interrupted` is raised.

    Returns:
        (master exit code, slave exit code, their stderr joined).

    Raises:
        Interrupted: after a signal, once both stations have ended.
    """
    out.mkdir(parents=True, exist_ok=True)
    base = [sys.executable, "-m", "teleop"]
    common: list[str] = []
    if scenario_path:
        common += ["--scenario", scenario_path]
    for o in overrides:
        common += ["--set", o]
    common += ["--out", str(out)] + (["--quiet"] if quiet else [])
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    live = live or {}
    procs: dict[str, subprocess.Popen] = {}
    stop: list[tuple[int, float]] = []  # (signal, when)

    def forward(signum: int, frame: object) -> None:
        if stop:  # once: a second Ctrl-C must not interrupt the stations' cleanup
            return
        stop.append((signum, time.monotonic()))
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signum)

    old = ({sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
           if threading.current_thread() is threading.main_thread() else {})
    deadline = time.monotonic() + timeout_s
    outputs = {}
    pdeath = _parent_death_signal()
    try:
        for role in ("slave", "master"):
            if stop:
                break
            extra = ["--live", live[role]] if role in live else []
            procs[role] = subprocess.Popen(base + [role] + common + extra, stdout=subprocess.PIPE,
                                           stderr=subprocess.PIPE, text=True, env=env,
                                           start_new_session=True, preexec_fn=pdeath)
        for role, p in procs.items():
            while True:
                limit = stop[0][1] + SHUTDOWN_GRACE_S if stop else deadline
                try:
                    o, e = p.communicate(timeout=max(0.05, min(0.5, limit - time.monotonic())))
                    break
                except subprocess.TimeoutExpired:
                    if time.monotonic() < limit:
                        continue
                    if stop:
                        p.kill()
                        o, e = p.communicate(timeout=10)
                        e += f"\n{role}: killed {SHUTDOWN_GRACE_S:g} s after the signal"
                    else:
                        p.terminate()
                        o, e = p.communicate(timeout=10)
                        e += f"\n{role}: terminated after {timeout_s:g} s"
                    break
            outputs[role] = (o or "") + (e or "")
            if p.returncode != 0 and not stop:  # a failed station: stop its peer instead of waiting
                for other in procs.values():
                    if other.poll() is None:
                        other.terminate()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    text = "\n".join(v for v in outputs.values() if v.strip())
    if stop:
        raise Interrupted(stop[0][0], text)
    return procs["master"].returncode, procs["slave"].returncode, text


def _arm_statuses(out: Path) -> dict[str, dict[str, int]]:
    """Counts of the MPSMC tick statuses in arm logs (``/arm`` ``status``), per role."""
    from teleop.common.runtime.mcaplog import read_arrays

    counts: dict[str, dict[str, int]] = {}
    for role in ("master", "slave"):
        arm = read_arrays(out / f"{role}.mcap", ["/arm"]).get("/arm", {})
        if "status" in arm:
            names, n = np.unique(arm["status"], return_counts=True)
            counts[role] = {str(a): int(b) for a, b in zip(names, n)}
    return counts


def run(args: argparse.Namespace) -> int:
    """``teleop demo``: 0, 2 on a bad scenario, 1 on a failed station, 130/143 when
    stopped by SIGINT/SIGTERM (both stations shut down cleanly first)."""
    try:
        return _run(args)
    except Interrupted as exc:
        print(f"teleop demo: {exc}; both stations stopped, logs closed in {args.out}/", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:  # before the stations started or after they ended
        print("teleop demo: interrupted", file=sys.stderr)
        return 130


def _run_hands_on(args: argparse.Namespace) -> int:
    """The Sec. 6.4 hands-on experiment (``[assist]``/``[experiment]`` file)."""
    from teleop.common.intent._torch import require_torch
    from teleop.common.stations.hands_on_experiment import load_assist_scenario, run_experiment

    clock = args.clock or "lockstep"
    from teleop.common.errors import ConfigError

    try:
        for flag, given in (("--station", getattr(args, "station", None)), ("--live", getattr(args, "live", None))):
            if given:
                raise ConfigError(flag, "not for a hands-on experiment file (no master and slave stations)")
        if args.duration is not None:
            raise ConfigError("--duration", "a hands-on experiment lasts its sequence; shorten it with "
                                            "--set experiment.subjects=N or experiment.sequence=[...]")
        require_torch()
        load_assist_scenario(args.scenario, list(args.overrides))  # every mistake before anything runs
        plot = None
        if not args.no_plot:
            from teleop.intent_plots import plot_experiment as plot
        print(f"teleop demo: hands-on assistance (Sec. 6.4) {args.scenario}, {clock} -> {args.out}/", flush=True)
        run_experiment(args.scenario, list(args.overrides), Path(args.out), clock=clock,
                       log=lambda s: print(f"  {s}", flush=True), plot=plot)
    except TeleopError as exc:
        print(f"teleop demo: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _run(args: argparse.Namespace) -> int:
    from teleop.summary import summarize_run
    from teleop.common.stations.hands_on_experiment import is_assist_scenario

    if is_assist_scenario(args.scenario):
        return _run_hands_on(args)
    if args.clock is None:
        args.clock = "realtime"

    station = getattr(args, "station", None)
    if station == "arm" and args.scenario is None:
        args.scenario = str(ARM_SCENARIO)
    overrides = station_overrides(station) + list(args.overrides) + [f'scenario.clock="{args.clock}"']
    if args.duration is not None:
        overrides.append(f"scenario.duration={args.duration}")
    overrides += loopback_overrides(free_port(), f"teleop/demo-{uuid.uuid4().hex[:8]}")
    try:
        scenario = load_scenario(args.scenario, overrides)
        import teleop.master  # noqa: F401  (registers the station factories)
        import teleop.slave  # noqa: F401
        from teleop.common.runtime.node import StationNode

        for role in ("master", "slave"):  # every configuration error, before any process
            StationNode(role, scenario, send=lambda b: None, schedule="stamp").close()
        if scenario.master.operator.source == "live" and not getattr(args, "live", None):
            from teleop.common.errors import ConfigError

            raise ConfigError("master.operator.source", '"live" needs --live [HOST:]PORT')
    except TeleopError as exc:
        print(f"teleop demo: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Interrupted):
        raise
    except Exception as exc:  # noqa: BLE001  (a bad scenario ends in a message, not a traceback)
        print(f"teleop demo: error: {args.scenario or 'scenario'}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    live: dict[str, str] = {}
    if getattr(args, "live", None):
        from teleop.common.runtime.live import parse_address

        try:
            host, port = parse_address(args.live)
        except TeleopError as exc:
            print(f"teleop demo: error: {exc}", file=sys.stderr)
            return 2
        ports = (free_port(), free_port()) if port == 0 else (port, port + 1)
        live = {"master": f"{host}:{ports[0]}", "slave": f"{host}:{ports[1]}"}
        print(f"teleop demo: live view: master ws://{live['master']}, slave ws://{live['slave']}", flush=True)
    print(f"teleop demo: {scenario.scenario.name}, scheme {scenario.scheme_name}, {args.clock}, "
          f"{scenario.scenario.duration:g} s -> {out}/")
    rc_m, rc_s, text = run_pair(args.scenario, overrides, out, timeout_s=scenario.scenario.duration * 3 + 60,
                                live=live)
    if rc_m != 0 or rc_s != 0:
        print(f"teleop demo: station failed (master {rc_m}, slave {rc_s}):\n{text}", file=sys.stderr)
        return 1
    assisted = scenario.master.assist.active and scenario.master.assist.enabled
    if assisted:  # the same run without the assistance, for the comparison (chapter 6)
        from teleop.summary import BASELINE_DIR

        print(f"teleop demo: again without the assistance -> {out / BASELINE_DIR}/", flush=True)
        base = overrides + ["master.assist.enabled=false"]  # later overrides win: a fresh port below
        base += loopback_overrides(free_port(), f"teleop/demo-{uuid.uuid4().hex[:8]}")
        rc_m, rc_s, text = run_pair(args.scenario, base, out / BASELINE_DIR,
                                    timeout_s=scenario.scenario.duration * 3 + 60)
        if rc_m != 0 or rc_s != 0:
            print(f"teleop demo: station failed without the assistance (master {rc_m}, slave {rc_s}):\n{text}",
                  file=sys.stderr)
            return 1
    s = summarize_run(scenario, out)
    if assisted:
        import json

        from teleop.summary import BASELINE_DIR, teleop_assistance_summary

        s["assistance"] = teleop_assistance_summary(scenario, out, out / BASELINE_DIR)
        (out / "summary.json").write_text(json.dumps(s, indent=2))
    if not args.no_plot:
        from teleop.plot import plot_logs

        plot_logs([out / "master.mcap", out / "slave.mcap"], out / "plot.png")
    m = s["metrics"]
    tb = s["time_base"]
    if tb:
        print(f"  clock offset slave - master: {tb['offset_s'] * 1e3:+.3f} ms +- {tb['uncertainty_s'] * 1e3:.3f} ms "
              f"(best of {tb['exchanges']} round trips); log times: {tb['log_time']}")
    d = s["delay"]["master_to_slave"].get("injected_delay", {})
    print(f"  steps: master {s['steps']['master']}, slave {s['steps']['slave']}; deadline misses: "
          f"master {s['deadline_misses']['master']}, slave {s['deadline_misses']['slave']}")
    for direction, p in s["packets"].items():
        print(f"  {direction}: sent {p['sent']}, delivered {p['delivered']}, dropped {p['dropped']}, "
              f"rejected {p['rejected']}")
    if d:
        print(f"  injected delay master->slave: {d['min'] * 1e3:.0f}-{d['max'] * 1e3:.0f} ms "
              f"(mean {d['mean'] * 1e3:.0f} ms)")
    for direction, stats in s["delay"].items():
        if "measured_delay" in stats and "injected_delay" in stats:
            print(f"  measured - injected delay {direction}: mean "
                  f"{(stats['measured_delay']['mean'] - stats['injected_delay']['mean']) * 1e3:.2f} ms")
    def na(x: float | None, fmt: str, scale: float = 1.0) -> str:
        return "n/a" if x is None else format(x * scale if scale != 1.0 else x, fmt)

    print(f"  contact: max force {m['max_contact_force']:.2f} N, hold force {na(m['hold_force_mean'], '.2f')} N, "
          f"contact losses {na(m['contact_losses'], 'd')}, hold fidelity {na(m['fidelity_hold'], '.3f')}, "
          f"stable {'n/a (the run ends before the hold does)' if m['stable'] is None else m['stable']}")
    print(f"  free-motion tracking error (RMS): {na(m['free_motion_tracking_rms'], '.2f', 1e3)} mm")
    if "vision" in s:
        v = s["vision"]
        print(f"  vision: occluded frames {v['occluded_frames']} (mj_ray), FoV violations {v['fov_violations']}, "
              f"states {' -> '.join(v['states_visited'])}, goal reached {v['goal_reached']}"
              + ("" if v["time_to_goal_s"] is None else f" at {v['time_to_goal_s']:.2f} s")
              + f", velocity tracking RMS {v['tracking_rms'] * 1e3:.1f} mm/s")
    if "assistance" in s:
        a = s["assistance"]
        print(f"  assistance at the master: operator energy per path length {a['without']['energy_per_length']:.3f} "
              f"-> {a['with']['energy_per_length']:.3f} J/m ({a['reduction_percent']:+.1f} %), "
              f"max |F_a| {a.get('max_assist_force', 0.0):.2f} N")
    statuses = _arm_statuses(out)
    if statuses:
        print("  MPSMC tick statuses: " + "; ".join(f"{role} {c}" for role, c in statuses.items()))
    print(f"  wrote {out}/summary.json" + ("" if args.no_plot else f", {out}/plot.png"))
    return 0
