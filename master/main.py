"""``teleop master``: the master station process.

Ports (key expressions of :mod:`teleop.common.wire.ports`, under ``transport.key_prefix``):
publishes ``master/state`` (x_m, x_m', F_h, F_e^d applied, plus the scheme's fields)
and ``master/ctl``; subscribes to ``slave/state`` and ``slave/ctl``.
"""

from __future__ import annotations

import argparse

from teleop.common.runtime.process import add_station_arguments, run_station_cli


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_station_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return run_station_cli("master", args)
