"""Helpers shared by the tests (imported as ``_support``)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

import pytest
from teleop.common.runtime.scenario import load_scenario
from teleop.common.scenario.config import Scenario

#: A short press scenario (approach 1 s, hold 2.5 s): contact settles by 2.5 s.
SHORT_PRESS = ["scenario.duration=5.0", "master.operator.start_delay=0.2",
               "master.operator.approach_time=1.0", "master.operator.hold_time=2.5",
               "master.operator.release_time=1.0"]


def make_scenario(*overrides: str, path: str | None = None) -> Scenario:
    """A validated scenario: the built-in defaults (or ``path``) plus overrides."""
    return load_scenario(path, list(overrides))


def validate_log(path) -> dict[str, int]:
    """Validates every record of an MCAP log against its channel's JSON schema (with the
    ``jsonschema`` package) and returns the count of records per topic.

    Raises:
        AssertionError: a record that fails its schema (the first of each topic shown).
    """
    import json

    import jsonschema
    from mcap.reader import make_reader

    validators: dict[int, jsonschema.protocols.Validator] = {}
    counts: dict[str, int] = {}
    errors: dict[str, str] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            v = validators.get(schema.id)
            if v is None:
                spec = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(spec)
                v = validators[schema.id] = jsonschema.Draft202012Validator(spec)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            err = next(iter(v.iter_errors(json.loads(message.data))), None)
            if err is not None and channel.topic not in errors:
                errors[channel.topic] = f"{err.message} at {list(err.path)} in {message.data[:300]!r}"
    assert not errors, f"{path}: records fail their schema: {errors}"
    return counts


@contextlib.contextmanager
def veth_namespaces(names: tuple[str, str], veths: tuple[str, str], addrs: tuple[str, str]):
    """Two network namespaces joined by a veth pair, ``addrs[i]/24`` on ``veths[i]`` in
    ``names[i]``, loopback up in both; removed on exit (root and iproute2 needed).

    Only addresses inside these namespaces are used, and the namespaces are this test's
    own (a stale pair of the same names is removed first).
    """
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.fail("the namespace test needs root and iproute2 (CI runs as root)")

    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    for ns in names:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    try:
        for ns in names:
            ip("netns", "add", ns)
        ip("link", "add", veths[0], "type", "veth", "peer", "name", veths[1])
        for ns, dev, addr in zip(names, veths, addrs, strict=True):
            ip("link", "set", dev, "netns", ns)
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield
    finally:
        subprocess.run(["ip", "link", "del", veths[0]], capture_output=True)  # if not moved yet
        for ns in names:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def run_and_sigkill(code: str, path, seconds: float) -> int:
    """Runs ``python -c code path``, waits for its "ready" line and ``seconds`` more,
    SIGKILLs it; returns the wall clock of the kill [ns]."""
    import signal
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(seconds)
        killed_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return killed_ns
