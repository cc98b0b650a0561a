"""``teleop certs DIR``: a private CA and the station certificates of an authenticated run.

Writes, with the ``cryptography`` package (no hand-rolled crypto):

- ``ca.pem`` (the certificate authority both stations trust; its key ``ca.key`` signs
  the others and can be moved off-line afterwards),
- ``master.pem``/``master.key``, ``slave.pem``/``slave.key`` and
  ``router.pem``/``router.key``: one certificate per role, its common name the one the
  access control of :mod:`teleop.channel.security` is keyed on
  (:data:`teleop.channel.security.COMMON_NAMES`).

Key files are written mode 0600, certificates 0644. Every certificate is valid both as
a TLS server and client (Zenoh's mutual TLS) and carries the subject alternative
names given with ``--host`` (default ``localhost`` and ``127.0.0.1``): the address a
peer connects to must be one of them (Zenoh verifies the name on connect).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from pathlib import Path

__all__ = ["add_arguments", "make_certs", "run"]

ROLES = ("master", "slave", "router")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="directory to write ca.pem and ROLE.pem/ROLE.key into")
    p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="address the stations (and router) are reached at, as a subject "
                        "alternative name of every certificate (repeatable; default: localhost, "
                        "127.0.0.1). Use ROLE=ADDR to give it to one role only.")
    p.add_argument("--days", type=int, default=365, help="validity [days] (default 365)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # also when the file existed with another mode


def _san(hosts: list[str]) -> list:
    from cryptography import x509

    out: list = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def make_certs(directory: str | Path, *, hosts: list[str] | None = None, days: int = 365,
               force: bool = False) -> dict[str, Path]:
    """Writes the CA and one certificate per role into ``directory``.

    Args:
        directory: created if missing.
        hosts: subject alternative names (``ADDR`` for every role, ``ROLE=ADDR`` for one).
        days: validity of every certificate.
        force: overwrite existing files.

    Returns:
        The paths written, by name (``ca``, ``master``, ``master_key`` ...).

    Raises:
        FileExistsError: a file exists and ``force`` is false.
        ValueError: a bad host or role in ``hosts``, or ``days`` < 1.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    from teleop.channel.security import COMMON_NAMES

    if days < 1:
        raise ValueError(f"--days must be >= 1, got {days}")
    common: list[str] = []
    per_role: dict[str, list[str]] = {r: [] for r in ROLES}
    for h in hosts or ["localhost", "127.0.0.1"]:
        role, sep, addr = h.partition("=")
        if sep:
            if role not in per_role or not addr:
                raise ValueError(f"--host {h!r}: ROLE=ADDR with ROLE one of {', '.join(ROLES)}")
            per_role[role].append(addr)
        else:
            common.append(h)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    names = ["ca.pem", "ca.key"] + [f"{r}.{e}" for r in ROLES for e in ("pem", "key")]
    existing = [n for n in names if (out / n).exists()]
    if existing and not force:
        raise FileExistsError(f"{out}: {', '.join(existing)} exist (use --force to overwrite)")

    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)
    until = now + dt.timedelta(days=days)

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "teleop-ca")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    written = {"ca": out / "ca.pem", "ca_key": out / "ca.key"}
    _write(written["ca"], ca.public_bytes(serialization.Encoding.PEM), 0o644)
    _write(written["ca_key"], pem_key(ca_key), 0o600)
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        cn = COMMON_NAMES[role]
        sans = _san([*common, *per_role[role]])
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
                .issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                             content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False,
                                             encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        written[role] = out / f"{role}.pem"
        written[f"{role}_key"] = out / f"{role}.key"
        _write(written[role], cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(written[f"{role}_key"], pem_key(key), 0o600)
    return written


def run(args: argparse.Namespace) -> int:
    try:
        paths = make_certs(args.dir, hosts=args.host, days=args.days, force=args.force)
    except (FileExistsError, ValueError) as exc:
        print(f"teleop certs: error: {exc}", file=sys.stderr)
        return 2
    d = Path(args.dir)
    print(f"teleop certs: CA and {', '.join(ROLES)} certificates in {d}/ "
          f"(common names teleop-ROLE; keys mode 0600)")
    print(f"  copy ca.pem plus master.pem/master.key to the master machine, ca.pem plus "
          f"slave.pem/slave.key to the slave machine; keep {paths['ca_key'].name} off both")
    return 0
