"""``teleop demo``: master and slave as two processes on loopback, then a summary.

Runs the default scenario (thesis Sec. 4.6: Mm = Ms = 0.2 kg, Dm = 20, Ds = 6,
Ks = 40, tau = 0.0189 s, variable 20-200 ms delay each way, a wall at 0.1 m with
Ke = 6000 N/m, the operator pressing into it and holding), or the one given, in real
time by default; ``--station arm`` runs the 7-DoF MPSMC arms of Sec. 4.7 instead
(``deploy/scenarios/sec4_7_arm.toml``). Each station is its own ``teleop master`` /
``teleop slave`` process with its own Zenoh session (peer mode on a free loopback
port, multicast scouting off). ``--out DIR`` receives ``master.mcap``, ``slave.mcap``, the
stations' reports, ``summary.json`` and ``plot.png``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
from teleop.common.errors import TeleopError
from teleop.common.runtime.scenario import load_scenario

__all__ = ["add_arguments", "free_port", "run", "run_pair"]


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
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="wall-clock loops (default) or deterministic lockstep")
    p.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    p.add_argument("--station", choices=("ideal", "arm"), default=None,
                   help="station kind of both ends: 'arm' runs the MPSMC-driven 7-DoF arms of "
                        "thesis Sec. 4.7 (default scenario: deploy/scenarios/sec4_7_arm.toml)")


#: the scenario ``--station arm`` runs when no ``--scenario`` is given (thesis Sec. 4.7)
ARM_SCENARIO = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "sec4_7_arm.toml"


def station_overrides(station: str | None) -> list[str]:
    """Overrides of ``--station``: both kinds (``arm`` also needs ``scenario.dof = 3``)."""
    if station is None:
        return []
    out = [f'master.kind="{station}"', f'slave.kind="{station}"']
    return out + (["scenario.dof=3"] if station == "arm" else [])


def loopback_overrides(port: int, prefix: str) -> list[str]:
    """Overrides putting both stations on ``tcp/127.0.0.1:port`` under ``prefix``."""
    ep = f'["tcp/127.0.0.1:{port}"]'
    return [f"transport.master_listen={ep}", "transport.master_connect=[]",
            "transport.slave_listen=[]", f"transport.slave_connect={ep}",
            f'transport.key_prefix="{prefix}"', 'transport.mode="peer"', 'transport.zenoh_config=""']


def run_pair(scenario_path: str | None, overrides: list[str], out: Path, *, timeout_s: float,
             quiet: bool = True) -> tuple[int, int, str]:
    """Starts slave and master processes and waits for both.

    Returns:
        (master exit code, slave exit code, their stderr joined).
    """
    out.mkdir(parents=True, exist_ok=True)
    base = [sys.executable, "-m", "teleop"]
    common: list[str] = []
    if scenario_path:
        common += ["--scenario", scenario_path]
    for o in overrides:
        common += ["--set", o]
    common += ["--out", str(out)] + (["--quiet"] if quiet else [])
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {role: subprocess.Popen(base + [role] + common, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env)
             for role in ("slave", "master")}
    deadline = time.monotonic() + timeout_s
    outputs = {}
    try:
        for role, p in procs.items():
            try:
                o, e = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
                o, e = p.communicate(timeout=10)
                e += f"\n{role}: terminated after {timeout_s:g} s"
            outputs[role] = (o or "") + (e or "")
            if p.returncode != 0:  # a failed station: stop its peer instead of waiting
                for other in procs.values():
                    if other.poll() is None:
                        other.terminate()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    text = "\n".join(v for v in outputs.values() if v.strip())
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
    from teleop.summary import summarize_run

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
    except TeleopError as exc:
        print(f"teleop demo: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    print(f"teleop demo: {scenario.scenario.name}, scheme {scenario.scheme_name}, {args.clock}, "
          f"{scenario.scenario.duration:g} s -> {out}/")
    rc_m, rc_s, text = run_pair(args.scenario, overrides, out, timeout_s=scenario.scenario.duration * 3 + 60)
    if rc_m != 0 or rc_s != 0:
        print(f"teleop demo: station failed (master {rc_m}, slave {rc_s}):\n{text}", file=sys.stderr)
        return 1
    s = summarize_run(scenario, out)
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
        return "n/a" if x is None else format(x * scale, fmt)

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
    statuses = _arm_statuses(out)
    if statuses:
        print("  MPSMC tick statuses: " + "; ".join(f"{role} {c}" for role, c in statuses.items()))
    print(f"  wrote {out}/summary.json" + ("" if args.no_plot else f", {out}/plot.png"))
    return 0
