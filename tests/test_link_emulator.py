"""The userspace link emulator (:mod:`fleet.link`): its grammar, the relay on plain sockets, and fleets behind it."""

from __future__ import annotations

import asyncio
import json
import subprocess
import time
from pathlib import Path

import pytest

from fleet.link import MECHANISM, LinkSpec, Partition, Relay
from fleet.transport import free_port

from .conftest import FLEET, STARTS

COMPARED = ("coverage", "d90", "d98", "overlap", "steps", "distance", "explore_bench_robot0_moves_98", "decisions")


# ----------------------------------------------------------------------------- grammar

def test_link_grammar() -> None:
    s = LinkSpec.parse("delay 50ms jitter 10ms loss 5% rate 1mbit")
    assert (s.delay_s, s.jitter_s, s.loss, s.rate_bps) == (pytest.approx(0.05), pytest.approx(0.01), 0.05, 1e6)
    assert s.transport == "quic" and LinkSpec.parse("delay 2s").transport == "tcp"
    assert LinkSpec.parse(s.text()) == s
    assert LinkSpec.parse("rate 500kbit delay 800us") == LinkSpec(delay_s=0.0008, rate_bps=5e5)
    for spec in (LinkSpec(0.0000015, 0.000001, 1e-7, 1.5), LinkSpec(2.5, 0.0, 1.0, 3e9)):
        assert LinkSpec.parse(spec.text()) == spec  # what the launcher hands its relays reads back exactly


@pytest.mark.parametrize(("text", "why"), [
    ("", "expects"), ("delay", "expects"), ("delay 50", "a time"), ("delay 50 ms", "expects"),
    ("delay -5ms", "a time"), ("delay 5ms delay 6ms", "twice"), ("loss 5", "percentage"), ("loss 150%", "at most"),
    ("rate 1mbps", "a rate"), ("rate 0mbit", "above 0"), ("delay 5ms jitter 10ms", "must not exceed"),
    ("reorder 5%", "unknown impairment"),
])
def test_bad_link_specs_say_why(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        LinkSpec.parse(text)


def test_partition_grammar() -> None:
    assert Partition.parse("1@5:2") == Partition(1, 5.0, 2.0)
    assert Partition.parse("0@1.5s:0.5s:cut") == Partition(0, 1.5, 0.5, cut=True)
    for bad in ("1@5", "x@1:2", "1@5:0", "1:5@2", "1@5:2:drop"):
        with pytest.raises(ValueError, match="partition"):
            Partition.parse(bad)


def test_fleet_up_refuses_a_bad_link_before_starting(tmp_path: Path, room_yaml: Path) -> None:
    for args, why in ((["--link", "delay 5"], "a time such as"), (["--partition", "7@1:1"], "names robot 7")):
        p = subprocess.run([*FLEET, "up", "--map", str(room_yaml), "--out", str(tmp_path), *args],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode != 0 and why in p.stderr, p.stderr
        assert not (tmp_path / "logs").exists()  # nothing was spawned


# ----------------------------------------------------------------------------- the relay on plain sockets

async def echo_server() -> tuple[asyncio.AbstractServer, int]:
    async def echo(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        while data := await r.read(65536):
            w.write(data)
            await w.drain()
        w.close()

    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def relayed(spec: LinkSpec, **kw) -> tuple[Relay, asyncio.AbstractServer]:
    server, port = await echo_server()
    relay = Relay(f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{port}", spec, **kw)
    await relay.start()
    return relay, server


async def round_trip(relay: Relay, payload: bytes, timeout: float = 10.0) -> float:
    r, w = await asyncio.open_connection("127.0.0.1", relay.port)
    t0 = time.monotonic()
    w.write(payload)
    await w.drain()
    got = await asyncio.wait_for(r.readexactly(len(payload)), timeout)
    assert got == payload
    w.close()
    return time.monotonic() - t0


def test_tcp_relay_delays_and_rate_limits() -> None:
    async def main() -> tuple[float, float, float]:
        relay, server = await relayed(LinkSpec(delay_s=0.05, jitter_s=0.01))
        rtt = await round_trip(relay, b"ping")
        slow, server2 = await relayed(LinkSpec(rate_bps=1e6))
        big = await round_trip(slow, bytes(range(256)) * 200)  # 51200 bytes each way at 1 Mbit/s: >= 0.41 s
        plain, server3 = await relayed(LinkSpec())
        fast = await round_trip(plain, b"ping")
        for x in (relay, slow, plain, server, server2, server3):
            await x.close() if isinstance(x, Relay) else x.close()
        assert relay.stats.bytes_up == relay.stats.bytes_down == 4
        return rtt, big, fast

    rtt, big, fast = asyncio.run(main())
    assert 0.08 <= rtt < 0.5  # two 50 +- 10 ms legs
    assert big >= 0.8 * 51200 * 8 / 1e6
    assert fast < 0.05


def test_tcp_relay_stall_holds_data_and_heal_delivers_it() -> None:
    async def main() -> None:
        relay, server = await relayed(LinkSpec())
        r, w = await asyncio.open_connection("127.0.0.1", relay.port)
        relay.stall()
        w.write(b"held")
        await w.drain()
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(r.readexactly(4), 0.3)
        relay.heal()
        assert await asyncio.wait_for(r.readexactly(4), 2.0) == b"held"  # the connection survived
        assert len(relay.stats.stalls) == 1 and relay.stats.stalls[0] >= 0.3
        w.close()
        await relay.close()
        server.close()

    asyncio.run(main())


def test_tcp_relay_cut_closes_and_refuses_until_healed() -> None:
    async def main() -> None:
        relay, server = await relayed(LinkSpec())
        r, w = await asyncio.open_connection("127.0.0.1", relay.port)
        assert await round_trip(relay, b"x") < 1.0
        await asyncio.sleep(0.05)
        relay.cut()
        assert await asyncio.wait_for(r.read(10), 2.0) == b""  # closed
        r2, _ = await asyncio.open_connection("127.0.0.1", relay.port)
        assert await asyncio.wait_for(r2.read(10), 2.0) == b""  # refused while cut
        relay.heal()
        assert await round_trip(relay, b"back") < 1.0
        assert relay.stats.refused == 1
        w.close()
        await relay.close()
        server.close()

    asyncio.run(main())


def test_a_tcp_relay_refuses_loss() -> None:
    with pytest.raises(ValueError, match="UDP|udp"):
        Relay("tcp/127.0.0.1:1", "tcp/127.0.0.1:2", LinkSpec(loss=0.1))


class Sink(asyncio.DatagramProtocol):
    """Collects the numbers of the datagrams that arrive (read as they come: no kernel buffer overflows)."""

    def __init__(self) -> None:
        self.got: list[int] = []

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.got.append(int.from_bytes(data, "big"))


def udp_survivors(seed: int, loss: float, n: int = 400) -> list[int]:
    """Which of ``n`` numbered datagrams cross a UDP relay with ``loss`` (and a 1 ms delay)."""

    async def main() -> list[int]:
        loop = asyncio.get_running_loop()
        rx, sink = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
        relay = Relay(f"udp/127.0.0.1:{free_port()}", f"udp/127.0.0.1:{rx.get_extra_info('sockname')[1]}",
                      LinkSpec(delay_s=0.001, loss=loss), seed=seed)
        await relay.start()
        tx, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", relay.port))
        for i in range(n):
            tx.sendto(i.to_bytes(4, "big"))
            await asyncio.sleep(0.0005)
        await asyncio.sleep(0.2)
        for t in (tx, rx):
            t.close()
        await relay.close()
        assert relay.stats.datagrams == n and relay.stats.dropped == n - len(sink.got)
        return sink.got

    return asyncio.run(main())


def test_udp_relay_drops_seeded() -> None:
    a, b, c = udp_survivors(1, 0.2), udp_survivors(1, 0.2), udp_survivors(2, 0.2)
    assert a == b != c  # the same seed drops the same datagrams
    assert 0.7 * 400 <= len(a) <= 0.9 * 400
    assert len(udp_survivors(0, 0.0)) == 400


# ----------------------------------------------------------------------------- fleets behind relays

def up(tmp: Path, room_yaml: Path, name: str, *args: str) -> dict:
    p = subprocess.run([*FLEET, "up", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot", "--quiet",
                        "--out", str(tmp / name), *args], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory, room_yaml: Path) -> tuple[dict, str]:
    """One run of room with no link in between (its metrics and trajectories), the reference of the lossy,
    slow and partitioned runs: run once for all of them."""
    return reference_run(tmp_path_factory.mktemp("clean"), room_yaml)


def reference_run(tmp: Path, room_yaml: Path, *args: str) -> tuple[dict, str]:
    """A run of room with no link in between: its result and trajectories."""
    run = up(tmp, room_yaml, "clean", *args)
    return run, (tmp / "clean" / "trajectories.csv").read_text()


SHORT = ("--target-coverage", "0.5")  # the slow and lossy links delay every step: a third of room's run shows it


@pytest.fixture(scope="module")
def clean_short(tmp_path_factory: pytest.TempPathFactory, room_yaml: Path) -> tuple[dict, str]:
    """A run of room to half its coverage with no link in between: the reference of the slow and lossy runs."""
    run, trajectories = reference_run(tmp_path_factory.mktemp("clean_short"), room_yaml, *SHORT)
    assert run["reason"] == "coverage" and 100 < run["steps"] < 250
    return run, trajectories


@pytest.mark.slow
@pytest.mark.e2e
def test_lockstep_behind_a_slow_link_equals_the_clean_run(tmp_path: Path, room_yaml: Path,
                                                          clean_short: tuple[dict, str]) -> None:
    clean, clean_trajectories = clean_short
    slow = up(tmp_path, room_yaml, "slow", "--link", "delay 10ms jitter 3ms", *SHORT)
    for k in COMPARED:
        assert clean[k] == slow[k], k
    assert clean_trajectories == (tmp_path / "slow" / "trajectories.csv").read_text()
    link = slow["link"]
    assert link["mechanism"] == MECHANISM and link["spec"] == "delay 10ms jitter 3ms" and link["transport"] == "tcp"
    assert set(link["relays"]) == {"0", "1"} and all(r["bytes_down"] > 0 for r in link["relays"].values())
    assert slow["wall_s"] > clean["wall_s"] + clean["steps"] * 0.01  # every step waited for the link
    assert all(p["exit_code"] == 0 for p in slow["processes"]) and len(slow["processes"]) == 5
    assert "link" not in clean


@pytest.mark.slow
@pytest.mark.e2e
def test_lockstep_survives_a_partition_of_one_robot(tmp_path: Path, room_yaml: Path, clean: tuple[dict, str]) -> None:
    clean, _ = clean
    cut = up(tmp_path, room_yaml, "part", "--partition", "1@0.5:2")
    for k in COMPARED:  # lock-step waits for the partitioned robot: the same run, only later
        assert clean[k] == cut[k], k
    (part,) = cut["partitions"]
    assert part["robot"] == 1 and part["mode"] == "stall" and part["began_s"] >= 0.5 and part["healed_s"] >= 2.5
    stalls = cut["link"]["relays"]["1"]["stalls"]
    assert len(stalls) == 1 and stalls[0] >= 1.9 and cut["link"]["relays"]["0"]["stalls"] == []
    assert cut["wall_s"] >= clean["wall_s"] + 1.5


@pytest.mark.slow
@pytest.mark.e2e
def test_a_partition_past_the_lease_takes_the_robot_out_and_it_rejoins_as_itself(tmp_path: Path,
                                                                                  room_yaml: Path) -> None:
    from fleet.transport import LEASE_S

    r = up(tmp_path, room_yaml, "long", "--link", "delay 5ms", "--partition", f"1@1:{2 * LEASE_S:g}")
    assert r["reason"] == "coverage"
    events = [(e["event"], e["robot"]) for e in r["events"]]
    assert events == [("died", 1), ("rejoined", 1)]  # gone once the lease ran out, back once healed
    died, back = r["events"]
    (part,) = r["partitions"]
    assert died["time_s"] - r["startup_s"] < part["healed_s"] and back["step"] > died["step"]
    assert sorted(x["robot"] for x in r["robots"]) == [0, 1]  # the same robot again, no duplicate
    one = next(x for x in r["robots"] if x["robot"] == 1)
    (proc,) = [p for p in r["processes"] if p["name"] == "robot-1"]
    assert one["alive"] and one["pid"] == proc["pid"] and proc["exit_code"] == 0
    st = r["robot_stats"]["1"]
    assert st["returns"] == 1 and st["merged_on_return"] > 0  # its kept map took what the fleet found meanwhile
    assert st["ticks"] > died["step"] + 10  # and it went on exploring
    assert all(p["exit_code"] == 0 for p in r["processes"]) and len(r["processes"]) == 5


@pytest.mark.slow
@pytest.mark.e2e
def test_lockstep_under_heavy_loss_equals_the_clean_run(tmp_path: Path, room_yaml: Path,
                                                        clean_short: tuple[dict, str]) -> None:
    clean, clean_trajectories = clean_short
    lossy = up(tmp_path, room_yaml, "lossy", "--link", "loss 20%", *SHORT)
    for k in COMPARED:  # QUIC retransmits what the relay drops: every tick and action arrives, only later
        assert clean[k] == lossy[k], k
    assert clean_trajectories == (tmp_path / "lossy" / "trajectories.csv").read_text()
    link = lossy["link"]
    assert link["transport"] == "quic" and link["spec"] == "delay 0ms loss 20%"
    for relay in link["relays"].values():  # the relay really dropped about a fifth of the datagrams
        assert 0.1 < relay["dropped"] / relay["datagrams"] < 0.3
    assert lossy["events"] == [] and lossy["rejected"] == {}
    assert all(p["exit_code"] == 0 for p in lossy["processes"]) and len(lossy["processes"]) == 5


@pytest.mark.slow
@pytest.mark.e2e
def test_a_robot_whose_link_heals_after_the_run_ended_is_told_and_ends_cleanly(tmp_path: Path,
                                                                               room_yaml: Path) -> None:
    r = up(tmp_path, room_yaml, "late", "--partition", "1@0.5:12")
    assert r["reason"] == "coverage" and [(e["event"], e["robot"]) for e in r["events"]] == [("died", 1)]
    (part,) = r["partitions"]
    assert part["healed_s"] >= 12.5 and part["healed_s"] > r["wall_s"]  # robot 0 finished alone before the heal
    assert r["ended_after_world"] == [1]  # the launcher's stand-in on the world's endpoint told it
    assert all(p["exit_code"] == 0 for p in r["processes"]) and len(r["processes"]) == 5
    assert r["robot_stats"]["1"]["ticks"] > 0  # its stats line: it ended as after a stop, not by SIGTERM
