"""A station process: scenario in, Zenoh session, control loop, MCAP log out.

``teleop master`` and ``teleop slave`` both come here. Order of events: load and
validate the scenario (a bad one fails before anything opens); build the node (the
scheme's start-up check runs here); open the log and the Zenoh session; handshake with
the peer; agree one time base (the clock offset and a common start instant,
:mod:`teleop.channel.clock_sync`, stated in the log's ``"clock"`` metadata and the
report's ``time_base``); run the loop (lockstep or real time, the latter from the
common start, with absolute MCAP log times); say ``bye``; close the log and the
session. The session and the log are closed on every exit path: normal end, an
error, SIGINT or SIGTERM (an open zenoh-python session would keep the process alive).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from teleop.channel.clock_sync import check_skew_window
from teleop.common.errors import ConfigError, TeleopError
from teleop.common.runtime.mcaplog import McapLog
from teleop.common.runtime.scenario import load_scenario
from teleop.common.runtime.versions import log_metadata
from teleop.common.scenario.config import Scenario
from teleop.common.wire.ports import keys

__all__ = ["add_station_arguments", "fingerprint", "run_station", "run_station_cli"]

log = logging.getLogger("teleop")

#: the common start instant is this long after the clock exchange [s]: time for the
#: start message to arrive and for both loops to get ready (a collector pass)
START_LEAD_S = 0.5


def add_station_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``teleop master`` and ``teleop slave``."""
    p.add_argument("--scenario", "-s", metavar="FILE", help="TOML scenario (default: the built-in Sec. 4.6 scenario)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set slave.environment.stiffness=600 (repeatable)")
    p.add_argument("--out", "-o", metavar="DIR", default=".", help="directory for ROLE.mcap and ROLE.json (default: .)")
    p.add_argument("--quiet", "-q", action="store_true", help="print nothing but errors")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="serve the log's topics and a 3-D scene to Foxglove over WebSocket "
                        "(default host: 127.0.0.1; port 0: a free one)")


def fingerprint(scenario: Scenario) -> str:
    """Hash of everything both stations must agree on (the scenario less ``transport``)."""
    d = scenario.to_dict()
    d.pop("transport", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


class _Terminated(SystemExit):
    pass


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated(128 + signum)


def log_writer(scenario: Scenario) -> bool | str:
    """The ``background`` of the station's :class:`McapLog` from ``log.writer``.

    ``"auto"``: real time hands the chunks to a writer process (the chunk work held the
    GIL inside 1 kHz control steps: ``benchmarks/bench_arm.py``); lockstep steps back to
    back, where a writer thread only contends for the GIL (measured: +10-30 % CPU per
    step), so it writes in line. ``TELEOP_LOG_INLINE=1`` writes in line always.
    """
    writer = scenario.log.writer
    if os.environ.get("TELEOP_LOG_INLINE"):
        writer = "inline"
    elif writer == "auto":
        writer = "inline" if scenario.scenario.clock == "lockstep" else "process"
    return {"inline": False, "thread": "thread", "process": "process"}[writer]


def run_station(role: str, scenario: Scenario, out_dir: str | Path,
                live: tuple[str, int] | None = None) -> dict[str, Any]:
    """Runs one station process to the end of the scenario.

    ``live``: (host, port) of a Foxglove WebSocket server publishing the log's topics
    (:mod:`teleop.common.runtime.live`); its address is printed on stdout.

    Returns:
        The station's report (also written to ``out_dir/ROLE.json``): loop timing,
        channel counters, watchdog trips.
    """
    from teleop.channel.transport import ZenohTransport
    from teleop.common.runtime.drivers import lockstep_loop, realtime_loop, rt_priority
    from teleop.common.runtime.node import StationNode

    rt_priority(scenario)  # a bad TELEOP_RT_PRIORITY fails here, before anything starts

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lockstep = scenario.scenario.clock == "lockstep"
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    mlog = McapLog(out / f"{role}.mcap", chunk_size=scenario.log.chunk_size,
                   flush_interval_s=None if lockstep else scenario.log.flush_interval,
                   metadata=log_metadata(scenario), background=log_writer(scenario))
    node: StationNode | None = None
    sink: Any = None
    try:
        transport_box: list[Any] = []
        node = StationNode(role, scenario, send=lambda b: transport_box[0].send(b),
                           schedule="stamp" if lockstep else "arrival", log=mlog,
                           wall_clock=not lockstep)
        if live is not None:
            from teleop.common.runtime.live import open_live

            sink = open_live(role, live, scenario, node)
            print(f"teleop {role}: live view on {sink.url}", flush=True)
        with ZenohTransport(scenario.transport, role, keys(scenario.transport.key_prefix),
                            lockstep=lockstep, base_dir=scenario.base_dir) as transport:
            transport_box.append(transport)
            t0 = time.perf_counter()
            run_id = transport.handshake(fingerprint(scenario), scenario.transport.startup_timeout)
            node.set_run_id(run_id)
            mlog.add_metadata("run", {"run_id": f"{run_id:016x}", "hellos_ignored": str(transport.hellos_ignored)})
            log.info("%s: peer found after %.3f s, run %016x", role, time.perf_counter() - t0, run_id)
            # One time base (also in lockstep, where it is only stated: times stay simulated).
            time_base = transport.synchronise_clocks(lead_s=START_LEAD_S,
                                                     timeout_s=scenario.transport.startup_timeout)
            log.info("%s: slave clock - master clock = %.3f +- %.3f ms", role,
                     time_base.offset_ns * 1e-6, time_base.uncertainty_ns * 1e-6)
            mlog.add_metadata("clock", time_base.metadata(realtime=not lockstep))
            check_skew_window(time_base, scenario.limits.clock_skew)
            try:
                if lockstep:
                    stats = lockstep_loop(node, transport, timeout_s=scenario.transport.lockstep_timeout)
                else:
                    stats = realtime_loop(node, transport, time_base=time_base)
            finally:
                transport.bye()
        report = {"role": role, "clock": scenario.scenario.clock, "run_id": f"{run_id:016x}",
                  "hellos_ignored": transport.hellos_ignored, "loop": stats.as_dict(),
                  "channel": node.counters(), "safety": node.safety_counters(),
                  "time_base": time_base.as_dict(), "node": repr(node),
                  # background log writer: most messages queued at once, waits on a full queue
                  "log": {"queue_peak": mlog.queue_peak, "queue_waits": mlog.queue_waits}}
        if sink is not None:
            sink.close()
            report["live"] = {"url": sink.url, "published": sink.published, "dropped": sink.dropped,
                              "commands": sink.command.received if sink.command else 0,
                              "rejected_commands": sink.command.rejected if sink.command else 0}
        (out / f"{role}.json").write_text(json.dumps(report, indent=2))
        return report
    finally:
        if sink is not None:
            sink.close()
        if node is not None:
            node.close()  # the station (viewer, renderer) and the log
        mlog.close()  # idempotent; also when the node could not be built
        signal.signal(signal.SIGTERM, old)


def run_station_cli(role: str, args: argparse.Namespace) -> int:
    """``teleop master|slave``: exit 0 on success, 2 on a bad scenario, 1 on a run error."""
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        scenario = load_scenario(args.scenario, args.overrides)
        # Build everything that can fail on configuration before any I/O.
        from teleop.common.runtime.node import StationNode

        StationNode(role, scenario, send=lambda b: None, schedule="stamp").close()
        from teleop.channel.transport import zenoh_config

        zenoh_config(scenario.transport, role, scenario.base_dir)  # TLS files, JSON5 file
        live = None
        if args.live is not None:
            from teleop.common.runtime.live import parse_address

            live = parse_address(args.live)
        if role == "master" and scenario.master.operator.source == "live" and live is None:
            raise ConfigError("master.operator.source", '"live" needs --live [HOST:]PORT')
    except TeleopError as exc:
        print(f"teleop {role}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001  (a bad scenario ends in a message, not a traceback)
        print(f"teleop {role}: error: {args.scenario or 'scenario'}: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 2
    try:
        report = run_station(role, scenario, args.out, live=live)
    except KeyboardInterrupt:
        print(f"teleop {role}: interrupted", file=sys.stderr)
        return 130
    except TeleopError as exc:
        print(f"teleop {role}: error: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        loop = report["loop"]
        ch = report["channel"]
        print(f"{role}: {loop['steps']} steps in {loop['wall_s']:.2f} s, deadline misses "
              f"{loop['deadline_misses']}, received {ch['received']} delivered {ch['delivered']} "
              f"dropped {ch['dropped']} rejected {ch['rejected']}, watchdog trips {ch['watchdog_trips']}")
    return 0
