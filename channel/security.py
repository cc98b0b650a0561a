"""The authenticated profile: Zenoh TLS with mutual authentication and access control.

With ``[transport.tls]`` set, every link is ``tls/`` and both ends present a certificate
of the run's private CA (``teleop certs DIR`` makes them); Zenoh then knows the peer's
certificate common name, and the access control below, keyed on it, decides what the
peer may do. Default deny; for the master station (the slave's mirrors it):

- ingress ``put`` on the slave's keys (``P/slave/**``: state and control) and ingress
  ``declare_subscriber`` on the master's keys, from the slave's certificate only;
- egress ``put`` on the master's keys and ``declare_subscriber`` on the slave's, to it.

So nobody without a certificate of the CA can connect, a certificate of the CA with
another name is heard on no key, and the master's certificate cannot put on the slave's
keys. Through a router (``mode = "client"``) the station's peer is the router's
certificate, and the router's access control (:func:`router_acl`, written out in
``deploy/zenoh/router.json5``) applies the same rules per station.
"""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path
from typing import Any

from teleop.common.errors import ConfigError

__all__ = ["COMMON_NAMES", "insecure_endpoints", "router_acl", "station_acl", "tls_files",
           "tls_link"]

log = logging.getLogger(__name__)

#: certificate common name of each role (``teleop certs`` writes them)
COMMON_NAMES = {"master": "teleop-master", "slave": "teleop-slave", "router": "teleop-router"}


def _other(role: str) -> str:
    return "slave" if role == "master" else "master"


def _owned(prefix: str, role: str) -> list[str]:
    """The key expressions a role publishes on (state and control)."""
    return [f"{prefix.rstrip('/')}/{role}/**"]


def station_acl(role: str, prefix: str, peer_cn: str) -> dict[str, Any]:
    """The ``access_control`` table of one station, default deny.

    Args:
        role: ``"master"`` or ``"slave"``.
        prefix: ``transport.key_prefix``.
        peer_cn: common name of the certificate on the other end of the link (the
            peer station, or the router in client mode).
    """
    me, peer = _owned(prefix, role), _owned(prefix, _other(role))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "peer_puts", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": peer},
            {"id": "peer_subscribes", "messages": ["declare_subscriber"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": me},
            {"id": "own_puts", "messages": ["put"], "flows": ["egress"], "permission": "allow",
             "key_exprs": me},
            {"id": "own_subscriptions", "messages": ["declare_subscriber"], "flows": ["egress"],
             "permission": "allow", "key_exprs": peer},
        ],
        "subjects": [{"id": "peer", "cert_common_names": [peer_cn]}],
        "policies": [{"rules": ["peer_puts", "peer_subscribes", "own_puts", "own_subscriptions"],
                      "subjects": ["peer"]}],
    }


def router_acl(prefix: str) -> dict[str, Any]:
    """The router's ``access_control``: each station's certificate may put on its own
    keys and subscribe to the other's; the router forwards them accordingly."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in ("master", "slave"):
        me, peer = _owned(prefix, role), _owned(prefix, _other(role))
        rules += [
            {"id": f"{role}_puts", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": me},
            {"id": f"{role}_subscribes", "messages": ["declare_subscriber"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": peer},
            {"id": f"to_{role}_puts", "messages": ["put"], "flows": ["egress"], "permission": "allow",
             "key_exprs": peer},
            {"id": f"to_{role}_subscriptions", "messages": ["declare_subscriber"], "flows": ["egress"],
             "permission": "allow", "key_exprs": me},
        ]
        policies.append({"rules": [f"{role}_puts", f"{role}_subscribes", f"to_{role}_puts",
                                   f"to_{role}_subscriptions"], "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": r, "cert_common_names": [COMMON_NAMES[r]]} for r in ("master", "slave")],
        "policies": policies,
    }


def tls_files(tls: Any, role: str, base_dir: str | Path) -> tuple[Path, Path, Path]:
    """The CA, certificate and key files of ``role`` from ``[transport.tls]``, resolved
    against ``base_dir`` (a cert or key left empty is ``ROLE.pem``/``ROLE.key`` beside
    the CA, the names ``teleop certs`` writes).

    Raises:
        ConfigError: naming ``transport.tls.KEY`` of a file that does not exist.
    """
    def resolve(p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else Path(base_dir) / q

    ca = resolve(tls.ca)
    cert = resolve(getattr(tls, f"{role}_cert") or str(Path(tls.ca).parent / f"{role}.pem"))
    key = resolve(getattr(tls, f"{role}_key") or str(Path(tls.ca).parent / f"{role}.key"))
    for name, path in (("ca", ca), (f"{role}_cert", cert), (f"{role}_key", key)):
        if not path.is_file():
            raise ConfigError(f"transport.tls.{name}", f"file not found: {path}")
    if key.stat().st_mode & 0o077:
        log.warning("the private key %s is readable by others (mode %o): chmod 600 it", key,
                    key.stat().st_mode & 0o777)
    return ca, cert, key


def tls_link(ca: Path, cert: Path, key: Path) -> dict[str, Any]:
    """The ``transport/link/tls`` table: mutual TLS, both sides with the same pair."""
    return {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def _is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def insecure_endpoints(endpoints: list[str] | tuple[str, ...]) -> list[str]:
    """The endpoints that listen beyond loopback without TLS (``tcp/0.0.0.0:7447``)."""
    out = []
    for ep in endpoints:
        proto, _, rest = ep.partition("/")
        if proto == "tls":
            continue
        host = rest.split("#")[0].split("?")[0].rsplit(":", 1)[0]
        if not _is_loopback(host):
            out.append(ep)
    return out
