"""The ``teleop`` command line: one sub-command per module of :mod:`teleop`.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; it is imported only when invoked, so ``teleop --help`` is fast
and a broken optional part cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: sub-command name -> (module under ``teleop``, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "master": ("teleop.master.main", "run the master station process"),
    "slave": ("teleop.slave.main", "run the slave station process"),
    "demo": ("teleop.demo", "run master and slave as two processes on loopback"),
    "plot": ("teleop.plot", "plot MCAP logs (positions, forces, energies)"),
    "sim": ("teleop.sim", "run a chapter-3 MPSMC simulation scenario"),
    "tune": ("teleop.tune", "Llewellyn tuning and stability certificate (Sec. 4.4-4.5)"),
    "matrix": ("teleop.matrix", "run a delay-injection test matrix"),
    "certs": ("teleop.certs", "make a CA and master/slave/router certificates (authenticated runs)"),
    "router": ("teleop.router", "run a Zenoh router from a JSON5 config (stand-in for zenohd)"),
    "intent": ("teleop.intent", "user-intention estimation and assistance (ch. 6): data, train, eval, assist"),
}


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, argparse.Namespace | None]:
    parser = argparse.ArgumentParser(prog="teleop", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        # Only import the module of the command actually invoked (or all for --help).
        if argv and argv[0] == name:
            importlib.import_module(module).add_arguments(p)
    return parser, None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        rc = int(module.run(args) or 0)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader closed the pipe early (``teleop matrix --list | head``): not an
        # error; point stdout at devnull so that the interpreter's final flush is quiet
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 0
    return rc


if __name__ == "__main__":
    sys.exit(main())
