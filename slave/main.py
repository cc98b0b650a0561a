"""``teleop slave``: the slave station process.

Ports (key expressions of :mod:`teleop.common.wire.ports`, under ``transport.key_prefix``):
publishes ``slave/state`` (x_s, x_s', F_e, plus the scheme's fields) and
``slave/ctl``; subscribes to ``master/state`` and ``master/ctl``.
"""

from __future__ import annotations

import argparse

from teleop.common.runtime.process import add_station_arguments, run_station_cli


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_station_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return run_station_cli("slave", args)
