"""The authenticated profile (issue 10, item 1): ``teleop certs``, ``[transport.tls]``
validation, the plaintext warning, and, in two network namespaces joined by a veth
pair, mutual TLS plus access control on certificate names against real Zenoh sessions:
no certificate, another CA, another name and the master's certificate on the slave's
key are all unheard; a normal authenticated run completes."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from _support import veth_namespaces
from cryptography import x509
from cryptography.x509.oid import NameOID
from teleop.certs import make_certs
from teleop.channel.security import COMMON_NAMES, insecure_endpoints, router_acl
from teleop.channel.transport import warn_if_exposed, zenoh_config
from teleop.cli import main as teleop_main
from teleop.common.errors import ConfigError
from teleop.common.runtime.mcaplog import is_complete
from teleop.common.runtime.scenario import load_scenario

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PROBE = HERE / "_zenoh_probe.py"


# ------------------------------------------------------------------ certificates, config

def test_certs_names_modes_and_chain(tmp_path: Path) -> None:
    rc = teleop_main(["certs", str(tmp_path / "c"), "--host", "10.0.0.1", "--host", "router=lab-router"])
    assert rc == 0
    ca = x509.load_pem_x509_certificate((tmp_path / "c" / "ca.pem").read_bytes())
    for role in ("master", "slave", "router"):
        cert = x509.load_pem_x509_certificate((tmp_path / "c" / f"{role}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == COMMON_NAMES[role]
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert any(str(ip) == "10.0.0.1" for ip in sans.get_values_for_type(x509.IPAddress))
        assert ("lab-router" in sans.get_values_for_type(x509.DNSName)) == (role == "router")
        assert stat.S_IMODE((tmp_path / "c" / f"{role}.key").stat().st_mode) == 0o600
        assert stat.S_IMODE((tmp_path / "c" / f"{role}.pem").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "c" / "ca.key").stat().st_mode) == 0o600
    assert teleop_main(["certs", str(tmp_path / "c")]) == 2, "existing files are not overwritten"


def _tls_overrides(ca: str, port: int = 7400, host: str = "127.0.0.1") -> list[str]:
    return [f'transport.tls={{ca="{ca}"}}', f'transport.master_listen=["tls/{host}:{port}"]',
            f'transport.slave_connect=["tls/{host}:{port}"]']


def test_tls_keys_validated_naming_the_key(tmp_path: Path, capsys, caplog) -> None:
    make_certs(tmp_path / "c")
    with pytest.raises(ConfigError) as exc:  # plaintext endpoint with TLS on
        load_scenario(None, [f'transport.tls={{ca="{tmp_path}/c/ca.pem"}}'])
    assert exc.value.key == "transport.master_listen[0]"
    with pytest.raises(ConfigError) as exc:  # tls/ endpoint without certificates
        load_scenario(None, ['transport.master_listen=["tls/127.0.0.1:7400"]'])
    assert exc.value.key == "transport.master_listen[0]"
    with pytest.raises(ConfigError) as exc:
        load_scenario(None, ["transport.tls={ca=3}"])
    assert exc.value.key == "transport.tls.ca"
    (tmp_path / "c" / "slave.key").chmod(0o644)
    sc = load_scenario(None, _tls_overrides(f"{tmp_path}/c/ca.pem"))
    zenoh_config(sc.transport, "slave", sc.base_dir)
    assert "readable by others" in caplog.text
    (tmp_path / "c" / "master.key").unlink()
    sc = load_scenario(None, _tls_overrides(f"{tmp_path}/c/ca.pem"))
    zenoh_config(sc.transport, "slave", sc.base_dir)  # the slave has its files
    with pytest.raises(ConfigError) as exc:
        zenoh_config(sc.transport, "master", sc.base_dir)
    assert exc.value.key == "transport.tls.master_key"
    # ... and the station says so before it starts anything (exit 2)
    args = ["master", "--out", str(tmp_path / "o"), "--quiet"]
    for o in _tls_overrides(f"{tmp_path}/c/ca.pem"):
        args += ["--set", o]
    assert teleop_main(args) == 2
    assert "transport.tls.master_key: file not found" in capsys.readouterr().err
    assert not (tmp_path / "o" / "master.mcap").exists()


def test_plaintext_beyond_loopback_warns(caplog) -> None:
    sc = load_scenario(None, ['transport.master_listen=["tcp/0.0.0.0:7447"]'])
    assert warn_if_exposed(zenoh_config(sc.transport, "master", sc.base_dir), "master") == ["tcp/0.0.0.0:7447"]
    assert "WITHOUT TLS" in caplog.text and caplog.records[-1].levelname == "WARNING"
    caplog.clear()
    sc = load_scenario(None, [])  # the loopback demo default: quiet
    assert warn_if_exposed(zenoh_config(sc.transport, "master", sc.base_dir), "master") == []
    assert caplog.text == ""


def test_plaintext_station_warns_on_stderr_at_start(tmp_path: Path) -> None:
    """A real station process (no peer: it gives up after its start-up timeout)."""
    p = subprocess.run([sys.executable, "-m", "teleop", "master", "--quiet", "--out", str(tmp_path),
                        "--set", 'transport.master_listen=["tcp/0.0.0.0:0"]',
                        "--set", "transport.startup_timeout=0.5"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr  # no slave answered
    assert "WITHOUT TLS" in p.stderr and "tcp/0.0.0.0:0" in p.stderr
    assert insecure_endpoints(["tcp/[::1]:1", "tcp/localhost:2", "tls/0.0.0.0:3", "udp/10.1.2.3:4"]) \
        == ["udp/10.1.2.3:4"]


def test_deploy_profiles_are_authenticated() -> None:
    import zenoh

    for name in ("two_machines_peer.toml", "two_machines_router.toml"):
        sc = load_scenario(REPO / "deploy" / "scenarios" / name)
        assert sc.transport.tls.enabled, name
        if not sc.transport.zenoh_config:  # else the endpoints are the file's (below)
            for ep in (*sc.transport.master_listen, *sc.transport.slave_connect):
                assert ep.startswith("tls/"), (name, ep)
    text = (REPO / "deploy" / "zenoh" / "router.json5").read_text()
    conf = zenoh.Config.from_json5(text)
    ref = zenoh.Config()
    ref.insert_json5("access_control", json.dumps(router_acl("teleop/lab")))  # normalised alike
    assert conf.get_json("access_control") == ref.get_json("access_control"), \
        "router.json5 carries router_acl('teleop/lab')"
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert all(ep.startswith("tls/") for ep in json.loads(conf.get_json("listen/endpoints")))
    for f in ("client.json5", "peer_master.json5", "peer_slave.json5"):
        c = zenoh.Config.from_json5((REPO / "deploy" / "zenoh" / f).read_text())
        eps = json.loads(c.get_json("listen/endpoints")) or []
        eps = eps if isinstance(eps, list) else []
        eps += json.loads(c.get_json("connect/endpoints")) or []
        assert eps and all(ep.startswith("tls/") for ep in eps), f
        assert json.loads(c.get_json("transport/link/tls"))["enable_mtls"] is True, f


# ------------------------------------------------------------------ network namespaces

NS = ("tlsa-m", "tlsa-s")
VETH = ("tla-m", "tla-s")
ADDR = ("10.213.79.1", "10.213.79.2")
PREFIX = "teleop/auth"


@pytest.fixture
def namespaces():
    with veth_namespaces(NS, VETH, ADDR):
        yield


def _scenario(tmp_path: Path, port: int, extra: str = "") -> Path:
    make_certs(tmp_path / "certs", hosts=[ADDR[0], "127.0.0.1"])
    make_certs(tmp_path / "other", hosts=[ADDR[0]])  # another CA, same names
    path = tmp_path / "auth.toml"
    path.write_text(f"""
[scenario]
duration = 2.0
clock = "lockstep"
{extra}
[transport]
key_prefix = "{PREFIX}"
master_listen = ["tls/{ADDR[0]}:{port}"]
slave_connect = ["tls/{ADDR[0]}:{port}"]
tls = {{ ca = "certs/ca.pem" }}
""")
    return path


def _in(ns: str, *cmd: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *cmd], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def test_mtls_and_access_control_between_namespaces(namespaces, tmp_path: Path) -> None:
    port = 7473
    scenario = _scenario(tmp_path, port)
    listener = _in(NS[0], str(PROBE), "listen", str(scenario), "9")
    assert json.loads(listener.stdout.readline()).get("ready"), listener.stderr.read()
    c, o = tmp_path / "certs", tmp_path / "other"
    tls_ep, tcp_ep = f"tls/{ADDR[0]}:{port}", f"tcp/{ADDR[0]}:{port}"
    attackers = {  # tag: (endpoint, ca, cert, key)
        "plain_tcp": (tcp_ep, "", "", ""),
        "no_cert": (tls_ep, str(c / "ca.pem"), "", ""),
        "other_ca": (tls_ep, str(o / "ca.pem"), str(o / "slave.pem"), str(o / "slave.key")),
        "other_name": (tls_ep, str(c / "ca.pem"), str(c / "router.pem"), str(c / "router.key")),
        "master_cert": (tls_ep, str(c / "ca.pem"), str(c / "master.pem"), str(c / "master.key")),
        # the control: the slave's own certificate is heard (so silence above means denial)
        "slave_cert": (tls_ep, str(c / "ca.pem"), str(c / "slave.pem"), str(c / "slave.key")),
    }
    procs = {tag: _in(NS[1], str(PROBE), "attack", ep, PREFIX, tag, *files)
             for tag, (ep, *files) in attackers.items()}
    res = {}
    for tag, p in procs.items():
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, (tag, err)
        res[tag] = json.loads(out.strip().splitlines()[-1])
    out, err = listener.communicate(timeout=60)
    assert listener.returncode == 0, err
    got = json.loads(out.strip().splitlines()[-1])["got"]
    heard_from = {(key.rsplit("/", 2)[-2] + "/" + key.rsplit("/", 1)[-1], tag) for key, tag in got}

    # No certificate (plain TCP or TLS without a client certificate), another CA:
    # no session at all.
    for tag in ("plain_tcp", "no_cert", "other_ca"):
        assert res[tag]["peers"] == 0, res[tag]
        assert not [k for k, t in heard_from if t == tag]
    # Right CA, another name: connected, but heard on no key, and hears nothing.
    assert res["other_name"]["peers"] == 1, res
    assert not [k for k, t in heard_from if t == "other_name"]
    assert res["other_name"]["heard"] == 0
    # The master's certificate cannot put on the slave's keys (nor, being a second
    # master, on the master's: the master station hears only the slave).
    assert res["master_cert"]["peers"] == 1
    assert not [k for k, t in heard_from if t == "master_cert"]
    assert res["master_cert"]["heard"] == 0
    # Control: the slave's certificate is heard on the slave's keys only, and receives
    # the master's states.
    assert {k for k, t in heard_from if t == "slave_cert"} == {"slave/state", "slave/ctl"}
    assert res["slave_cert"]["heard"] > 0


def test_authenticated_run_completes_between_namespaces(namespaces, tmp_path: Path) -> None:
    port = 7474
    scenario = _scenario(tmp_path, port)
    args = ["-m", "teleop"]
    slave = _in(NS[1], *args, "slave", "-s", str(scenario), "--out", str(tmp_path), "--quiet")
    master = _in(NS[0], *args, "master", "-s", str(scenario), "--out", str(tmp_path), "--quiet")
    for p in (master, slave):
        out, err = p.communicate(timeout=90)
        assert p.returncode == 0, err
        assert "WITHOUT TLS" not in err
    for role in ("master", "slave"):
        rep = json.loads((tmp_path / f"{role}.json").read_text())
        assert rep["channel"]["delivered"] > 100 and rep["channel"]["rejected"] == 0
        assert is_complete(tmp_path / f"{role}.mcap")


def test_router_profile_between_namespaces(namespaces, tmp_path: Path) -> None:
    """The router profile: ``teleop router -c deploy/zenoh/router.json5`` in one
    namespace, both stations its clients from the other. During the run a certificate
    of another name and the master's certificate put junk on every key: only the
    master certificate's puts on the master's state key reach the slave (rejected
    there as malformed: the control that the attackers were connected); nothing
    reaches the master."""
    make_certs(tmp_path / "certs", hosts=[ADDR[0]])
    client = (REPO / "deploy" / "zenoh" / "client.json5").read_text().replace(
        "tls/192.0.2.1:7447", f"tls/{ADDR[0]}:7447")
    (tmp_path / "client.json5").write_text(client)
    scenario = tmp_path / "router.toml"
    scenario.write_text(f"""
[scenario]
duration = 8.0
clock = "realtime"
[master.operator]
start_delay = 0.2
approach_time = 1.0
hold_time = 2.5
release_time = 1.0
[transport]
zenoh_config = "client.json5"
key_prefix = "teleop/lab"
tls = {{ ca = "certs/ca.pem" }}
""")
    router = _in(NS[0], "-m", "teleop", "router", "-c", str(REPO / "deploy" / "zenoh" / "router.json5"),
                 cwd=tmp_path)
    try:
        assert "listening" in router.stdout.readline(), router.stderr.read()
        out = tmp_path / "out"
        slave = _in(NS[1], "-m", "teleop", "slave", "-s", str(scenario), "--out", str(out), "--quiet")
        master = _in(NS[1], "-m", "teleop", "master", "-s", str(scenario), "--out", str(out), "--quiet")
        _wait_running(out / "slave.mcap", "/slave/state", slave)
        c = tmp_path / "certs"
        ep = f"tls/{ADDR[0]}:7447"
        attackers = {tag: _in(NS[1], str(PROBE), "attack", ep, "teleop/lab", tag, str(c / "ca.pem"),
                              str(c / f"{name}.pem"), str(c / f"{name}.key"))
                     for tag, name in (("other_name", "router"), ("master_cert", "master"))}
        res = {}
        for tag, p in attackers.items():
            o, e = p.communicate(timeout=60)
            assert p.returncode == 0, e
            res[tag] = json.loads(o.strip().splitlines()[-1])
        for p in (master, slave):
            o, e = p.communicate(timeout=90)
            assert p.returncode == 0, e
    finally:
        router.send_signal(15)
        router.communicate(timeout=30)
    assert router.returncode == 143
    for tag in ("other_name", "master_cert"):
        assert res[tag]["peers"] == 1, res  # connected to the router ...
        assert res[tag]["heard"] == 0, res  # ... which gave it nothing
    reps = {role: json.loads((out / f"{role}.json").read_text()) for role in ("master", "slave")}
    for role, rep in reps.items():
        assert rep["channel"]["delivered"] > 500, rep
        assert is_complete(out / f"{role}.mcap")
    assert reps["master"]["channel"]["rejected"] == 0, reps["master"]  # nobody on the slave's keys
    # 5 puts of the master certificate on master/state: allowed by the router (it is
    # the master's certificate), rejected by the slave's codec; the other name: none.
    assert reps["slave"]["channel"]["rejected"] == 5, reps["slave"]


def _wait_running(path: Path, topic: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    import time

    from teleop.common.runtime.mcaplog import read_topic_arrays

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if len(read_topic_arrays(path, topic).get("t", [])) > 100:
                return
        except Exception:  # not there yet, or being written
            pass
        time.sleep(0.2)
    raise AssertionError(f"{path} did not start")
