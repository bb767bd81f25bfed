"""Secured fleets: TLS with mutual certificates and user/password, on loopback, with real processes."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from fleet import messages as m
from fleet.security import Security, SecurityError, make_test_set
from fleet.transport import Node, free_port, make_config

from .conftest import FLEET, wait_until


@pytest.fixture(scope="module")
def security(tmp_path_factory) -> Security:
    return Security.load(make_test_set(tmp_path_factory.mktemp("sec")))


def outsiders(sec: Security, tmp: Path) -> dict[str, Security | None]:
    """Sessions that must not get in: no TLS, TLS without credentials, wrong password, a foreign CA."""
    foreign = Security.load(make_test_set(tmp / "foreign"))
    return {"plain tcp": None,
            "tls without credentials": Security(sec.source, sec.ca, sec.certificate, sec.key),
            "wrong password": Security(sec.source, sec.ca, sec.certificate, sec.key, sec.user, "guess", sec.users),
            "certificate of another CA": Security(foreign.source, foreign.ca, foreign.certificate, foreign.key,
                                                  sec.user, sec.password, sec.users)}


def try_to_get_in(ep: str, sec: Security | None) -> bool:
    """Whether a session with ``sec`` can open a link to ``ep`` at all."""
    try:
        node = Node(make_config("client", connect=[ep], connect_timeout_s=1.5, security=sec or _none()))
    except ConnectionError:
        return False
    node.close()
    return True


def delivered(sender: Node, receiver: Node, key: str, payload: bytes) -> bool:
    """Put ``payload`` once; whether it reached ``receiver`` (a new subscription takes a moment to propagate)."""
    sender.put_raw(key, payload)
    item = receiver.inbox.get(timeout=0.1)
    assert item is None or item.payload == payload
    return item is not None


def _none() -> Security:
    return Security(Path("none"))  # no TLS, no auth: a plain session even where FLEET_SECURITY is set


@pytest.mark.slow
def test_only_credentialed_sessions_publish_and_read(security: Security, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Node(make_config("router", listen=[ep], security=security)) as router:
        router.subscribe("fleet/s/in", "in")
        with Node(make_config("client", connect=[ep], security=security)) as member:
            member.subscribe("fleet/s/out", "out")
            wait_until(lambda: delivered(member, router, "fleet/s/in", b"hello"), 10, "hello at the router")
            wait_until(lambda: delivered(router, member, "fleet/s/out", b"welcome"), 10, "welcome at the member")
        while (item := router.inbox.get(timeout=0.5)) is not None:  # the repeats put before the first arrived
            assert item.payload == b"hello"
        for name, sec in outsiders(security, tmp_path).items():
            assert not try_to_get_in(ep, sec), name
        assert router.inbox.get(timeout=0.5) is None  # nothing got in


@pytest.mark.slow
@pytest.mark.e2e
def test_secured_fleet_completes_and_keeps_outsiders_out(security: Security, tmp_path: Path) -> None:
    out = tmp_path / "secured"
    p = subprocess.Popen([*FLEET, "--security", str(security.source), "up", "--map", "office", "--clock", "realtime",
                          "--speeds", "160", "--out", str(out), "--quiet", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "fleet.json").exists():
            assert time.monotonic() < deadline and p.poll() is None, "the secured fleet did not start"
            time.sleep(0.1)
        info = json.loads((out / "fleet.json").read_text())

        def member_sees_the_fleet() -> bool:
            try:
                with Node(make_config("client", connect=info["connect"], security=security)) as member:
                    return bool(member.alive_tokens(m.key(info["run"], "alive", "robot", "*")))
            except ConnectionError:  # the fleet's endpoints are not listening yet
                return False

        wait_until(member_sees_the_fleet, 60, "a credentialed member to see the fleet's robots")
        shut_out = outsiders(security, tmp_path)
        for name in ("plain tcp", "certificate of another CA"):  # every kind is tried in the test above
            sec = shut_out[name]
            for ep in info["connect"]:
                assert not try_to_get_in(ep, sec), name
        assert p.poll() is None  # the fleet was running all along: the outsiders were refused, not late
        stdout, stderr = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr
    r = json.loads(stdout.strip().splitlines()[-1])
    assert r["coverage"] >= 0.98 and r["rejected_total"] == 0


def test_bad_security_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("tls: {ca: missing.pem, certificate: x, key: y}\n")
    with pytest.raises(SecurityError, match="no such file"):
        Security.load(bad)
    bad.write_text("tls: [1, 2\n")
    with pytest.raises(SecurityError, match="YAML"):
        Security.load(bad)
    bad.write_text("auth: {user: fleet}\n")
    with pytest.raises(SecurityError, match="auth needs"):
        Security.load(bad)
    p = subprocess.run([*FLEET, "--security", str(bad), "up"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "auth needs" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.slow
def test_quic_links_take_the_security_sets_mutual_tls(security: Security, tmp_path: Path) -> None:
    tcp, quic = f"tcp/127.0.0.1:{free_port()}", f"quic/127.0.0.1:{free_port()}"
    with Node(make_config("router", listen=[tcp, quic], security=security)) as router:
        router.subscribe("fleet/q/in", "in")
        with Node(make_config("client", connect=[quic], security=security)) as member:
            wait_until(lambda: delivered(member, router, "fleet/q/in", b"over quic"), 10, "a put over QUIC")
        shut_out = outsiders(security, tmp_path)
        for name in ("certificate of another CA", "wrong password"):
            assert not try_to_get_in(quic, shut_out[name]), name
        assert not try_to_get_in(tcp, None)  # allowing quic/ did not let plain TCP in


@pytest.mark.slow
@pytest.mark.e2e
def test_a_secured_fleet_runs_behind_lossy_links(security: Security, tmp_path: Path, room_yaml: Path) -> None:
    out = tmp_path / "lossy"
    p = subprocess.run([*FLEET, "--security", str(security.source), "up", "--map", str(room_yaml), "--starts",
                        "60,60", "150,150", "--link", "loss 5%", "--out", str(out), "--quiet", "--json", "--no-plot"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["reason"] == "coverage" and r["link"]["transport"] == "quic"
    assert all(relay["dropped"] > 0 for relay in r["link"]["relays"].values())  # the loss was real
    assert not (out / "link-tls").exists()  # the security set's certificates, not a throwaway set
    assert all(proc["exit_code"] == 0 for proc in r["processes"]) and r["rejected_total"] == 0
