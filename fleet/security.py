"""Secured multi-host links: Zenoh TLS (mutual, certificates the user provides) and user/password auth.

Everything is set from one YAML file (paths relative to it)::

    tls:
      ca: ca.pem              # the CA that signed every node's certificate
      certificate: node.pem   # this node's certificate (SANs: the hosts it listens on)
      key: node.key           # its private key
    auth:
      user: fleet
      password: "..."         # what this node presents
      users: users.txt        # "user:password" lines it accepts from others

A process uses it when given ``--security FILE`` or when ``FLEET_SECURITY`` names
the file (the launcher passes it on to every process it spawns). With TLS, every
``tcp/`` endpoint becomes ``tls/``, plain TCP links are refused, and both sides of
every link must show a certificate signed by the CA (mutual TLS). :func:`make_test_set`
writes a self-signed set for testing.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import yaml

ENV = "FLEET_SECURITY"


class SecurityError(ValueError):
    """A security file that cannot be used; the message says why."""


@dataclass(frozen=True)
class Security:
    """TLS files and credentials for this process's Zenoh session."""

    source: Path
    ca: Path | None = None
    certificate: Path | None = None
    key: Path | None = None
    user: str | None = None
    password: str | None = None
    users: Path | None = None

    @property
    def tls(self) -> bool:
        return self.ca is not None

    @staticmethod
    def load(path: str | Path) -> Security:
        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise SecurityError(f"{path}: cannot read the security file ({exc.strerror})") from None
        except yaml.YAMLError as exc:
            raise SecurityError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(doc, dict) or not set(doc) <= {"tls", "auth"} or not doc:
            raise SecurityError(f"{path}: expected a mapping with 'tls' and/or 'auth'")
        tls, auth = doc.get("tls") or {}, doc.get("auth") or {}
        if not isinstance(tls, dict) or not isinstance(auth, dict):
            raise SecurityError(f"{path}: 'tls' and 'auth' must be mappings")

        def file(section: dict, name: str, where: str) -> Path | None:
            if section.get(name) is None:
                return None
            p = (path.parent / str(section[name])).resolve()
            if not p.is_file():
                raise SecurityError(f"{path}: {where}.{name} = {section[name]!r}: no such file ({p})")
            return p

        s = Security(path, file(tls, "ca", "tls"), file(tls, "certificate", "tls"), file(tls, "key", "tls"),
                     None if auth.get("user") is None else str(auth["user"]),
                     None if auth.get("password") is None else str(auth["password"]), file(auth, "users", "auth"))
        if tls and not (s.ca and s.certificate and s.key):
            raise SecurityError(f"{path}: tls needs ca, certificate and key")
        if auth and not (s.user and s.password and s.users):
            raise SecurityError(f"{path}: auth needs user, password and users")
        return s

    def endpoint(self, ep: str) -> str:
        """``tcp/HOST:PORT`` as ``tls/HOST:PORT`` when TLS is on."""
        return "tls/" + ep[4:] if self.tls and ep.startswith("tcp/") else ep

    def apply_certificates(self, conf) -> None:
        """Write only the TLS files into a ``zenoh.Config`` (Zenoh's ``tls/`` and ``quic/`` links read them)."""
        for key, value in (("root_ca_certificate", self.ca), ("listen_certificate", self.certificate),
                           ("listen_private_key", self.key), ("connect_certificate", self.certificate),
                           ("connect_private_key", self.key)):
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(value)))
        # Certificates name hosts; fleets are often addressed by IP, and the CA check stays.
        conf.insert_json5("transport/link/tls/verify_name_on_connect", "false")

    def apply(self, conf, quic: bool = False) -> None:
        """Write the TLS and auth settings into a ``zenoh.Config``; ``quic`` also allows ``quic/`` links.

        Zenoh's QUIC link reads the same TLS settings (CA, certificate, key, mutual checks), so a lossy
        link (``fleet up --link "loss N%"``) runs over QUIC with this set's certificates; plain TCP and
        UDP stay refused.
        """
        if self.tls:
            self.apply_certificates(conf)
            conf.insert_json5("transport/link/tls/enable_mtls", "true")
            conf.insert_json5("transport/link/protocols", '["tls", "quic"]' if quic else '["tls"]')
        if self.user:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(self.users)))


def from_env() -> Security | None:
    """The security settings ``FLEET_SECURITY`` names, if it is set."""
    path = os.environ.get(ENV)
    return Security.load(path) if path else None


def make_test_set(folder: Path, hosts: list[str] | None = None, user: str = "fleet", days: int = 30) -> Path:
    """A self-signed CA, one node certificate for ``hosts`` (default 127.0.0.1, localhost), credentials,
    and the ``security.yaml`` that uses them. For testing: real deployments bring their own CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder.mkdir(parents=True, exist_ok=True)
    hosts = hosts or ["127.0.0.1", "localhost"]
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fleet test CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM

    def private(k) -> bytes:
        return k.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    password = secrets.token_urlsafe(18)
    files = {"ca.pem": ca.public_bytes(pem), "ca.key": private(ca_key), "node.pem": cert.public_bytes(pem),
             "node.key": private(key), "users.txt": f"{user}:{password}\n".encode()}
    for name, data in files.items():
        p = folder / name
        p.write_bytes(data)
        p.chmod(0o600)
    doc = {"tls": {"ca": "ca.pem", "certificate": "node.pem", "key": "node.key"},
           "auth": {"user": user, "password": password, "users": "users.txt"}}
    path = folder / "security.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    path.chmod(0o600)
    return path
