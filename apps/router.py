"""``teleop router -c FILE``: a Zenoh router from a JSON5 configuration, until SIGINT or
SIGTERM (a stand-in for ``zenohd -c FILE`` where zenohd is not installed; it is the
same Zenoh router, opened through zenoh-python).

The authenticated profile is ``deploy/zenoh/router.json5``: mutual TLS with the
router's certificate (``teleop certs``) and access control on the stations' names.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", metavar="FILE", required=True, help="Zenoh JSON5 configuration (mode router)")


def run(args: argparse.Namespace) -> int:
    import json

    import zenoh
    from teleop.channel.transport import warn_if_exposed

    try:
        conf = zenoh.Config.from_file(args.config)
    except Exception as exc:  # noqa: BLE001  (zenoh raises ZError)
        print(f"teleop router: error: {args.config}: {exc}", file=sys.stderr)
        return 2
    if json.loads(conf.get_json("mode")) != "router":
        print(f"teleop router: error: {args.config}: mode must be \"router\"", file=sys.stderr)
        return 2
    warn_if_exposed(conf, "router")
    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        got.append(signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001
        print(f"teleop router: error: cannot open: {exc}", file=sys.stderr)
        return 1
    with session:
        print(f"teleop router: {session.info.zid} listening on "
              f"{json.loads(conf.get_json('listen/endpoints'))}", flush=True)
        while not stop.wait(0.5):
            pass
    return 128 + got[0] if got else 0
