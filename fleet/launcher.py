"""``fleet up``: start a world-simulator process and N robot processes on this host.

The launcher opens an embedded Zenoh router on loopback (no server to install or
start), spawns every process with its own PID (``subprocess``, never fork), shows
coverage progress, carries out ``--kill ID@WHEN`` fault injections with real
SIGKILLs, and on exit (or Ctrl-C) stops the fleet, reaps every child and adds each
process's PID and exit status to the run's ``metrics.json``. With ``--link`` or
``--partition`` each robot reaches the world through its own :mod:`fleet.link` relay
process (userspace link emulation: delay, jitter, rate, loss over UDP, partitions); with
``--link-via netns`` each robot runs in a network namespace of its own instead, behind a veth
pair that the kernel shapes (:mod:`fleet.netns`).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import os
import secrets
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import quote

from fleet import messages as msg
from fleet import netns, report
from fleet.link import MECHANISM, LinkSettings, LinkSpec, Partition
from fleet.options import TOKEN_ENV, option_words, settings_argv
from fleet.settings import LiveSettings, RobotSettings, WatchSettings, WorldSettings
from fleet.spawn import python_module, reap, spawn
from fleet.transport import LEASE_S, LINK_TLS_ENV, LOSSY_LEASE_S, Node, free_port, make_config

log = logging.getLogger(__name__)

WORLD = -1  # the world process, as a --kill target
DASHBOARD_START_S = 60.0  # how long the launcher waits for its dashboard (or Foxglove server) to answer
# Once the world has ended a run, how long the launcher waits for its other processes before SIGTERM, plus one
# Zenoh lease when robots are still running (a robot whose done tick was lost learns that the world is gone
# only when its lease runs out): counted from the world's end, or from the last partition's heal when
# --partition heals one after that (heals due more than HEAL_WAIT_S after the world's end are not waited for).
END_GRACE_S = 10.0
HEAL_WAIT_S = 60.0
# After Ctrl-C, how long robots still running when the world has ended get to end by themselves before SIGTERM:
# one that missed the world's last message behind a lossy link would otherwise wait out its whole lease.
INTERRUPT_GRACE_S = 3.0
STOP_EVERY_S = 0.5  # how often a stop is repeated: to a world that may not listen yet, by the stand-in after it


class ChildFailed(RuntimeError):
    """A child process died while the run was starting (or the world died without results): the run stops."""


@dataclass
class KillRule:
    """SIGKILL robot ``robot`` (``WORLD``: the world process) when coverage reaches ``coverage`` or after
    ``seconds``."""

    robot: int
    coverage: float | None = None
    seconds: float | None = None
    done: bool = False

    @staticmethod
    def parse(text: str) -> KillRule:
        """``"1@0.4"`` (coverage fraction), ``"1@20s"`` (seconds after the run started); ID ``world``
        kills the world-simulator process (the launcher restarts it from its saved state)."""
        try:
            rid, when = text.split("@")
            target = WORLD if rid == "world" else int(rid)
            if when.endswith("s"):
                rule = KillRule(target, seconds=float(when[:-1]))
            else:
                rule = KillRule(target, coverage=float(when))
        except ValueError:
            raise ValueError(f"--kill expects ID@FRACTION or ID@SECONDSs (e.g. 1@0.4, 0@20s, world@0.5), "
                             f"got {text!r}") from None
        if rule.coverage is not None and not 0 <= rule.coverage <= 1:
            raise ValueError(f"--kill coverage must be within 0..1, got {rule.coverage}")
        return rule

    def due(self, coverage: float, elapsed: float) -> bool:
        if self.coverage is not None:
            return coverage >= self.coverage
        return elapsed >= (self.seconds or 0.0)


@dataclass
class Child:
    """A spawned process."""

    name: str
    robot: int | None
    proc: subprocess.Popen
    log: Path
    killed_by_launcher: bool = False

    def record(self) -> dict:
        rc = self.proc.returncode
        out = {"name": self.name, "pid": self.proc.pid, "exit_code": rc,
               "signal": signal.Signals(-rc).name if rc is not None and rc < 0 else None,
               "killed_by_launcher": self.killed_by_launcher, "log": str(self.log)}
        if self.robot is not None:
            out["robot"] = self.robot
        return out

    @property
    def is_world(self) -> bool:
        return self.name == "world" or self.name.startswith("world-")

    def failure(self, lines: int = 8) -> str:
        """Which process ended, how, and the end of its log: what a user needs to see why."""
        rc = self.proc.returncode
        how = f"signal {signal.Signals(-rc).name}" if rc is not None and rc < 0 else f"exit {rc}"
        try:
            tail = self.log.read_text(errors="replace").splitlines()[-lines:]
        except OSError as exc:
            tail = [f"(no log: {exc})"]
        shown = "\n".join(f"    {line}" for line in tail) if tail else "    (its log is empty)"
        return f"{self.name} (pid {self.proc.pid}) ended ({how}); the end of {self.log}:\n{shown}"


@dataclass
class Launch:
    """What ``fleet up`` needs; built from the command line by :mod:`fleet.cli`."""

    robots: int
    policy: str
    out: Path
    world: WorldSettings = field(default_factory=WorldSettings)  # its run, robots, out and policy: the launch's
    robot: RobotSettings = field(default_factory=RobotSettings)  # every robot's; its run, id, policy, speed: ours
    speeds: list[float] = field(default_factory=list)
    run: str = ""
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    kills: list[KillRule] = field(default_factory=list)
    quiet: bool = False
    timeout_s: float = 0.0
    world_restarts: int = 3  # times the world process is restarted from its saved state after dying
    dashboard_port: int | None = None
    link: LinkSpec | None = None  # impair every robot's link to the world (a relay per robot)
    partitions: list[Partition] = field(default_factory=list)
    link_seed: int = 0
    link_via: str = "relay"  # how links are impaired: "relay" (fleet.link processes) or "netns" (fleet.netns)
    foxglove_port: int | None = None  # serve the run live to Foxglove (fleet.live) on 127.0.0.1:PORT
    map: str = ""  # the run's --map (the Foxglove server reads its resolution and origin)

    @property
    def relayed(self) -> bool:
        """Whether robots reach the world through :mod:`fleet.link` relays."""
        return (self.link is not None or bool(self.partitions)) and self.link_via == "relay"

    @property
    def in_netns(self) -> bool:
        """Whether each robot runs in a network namespace of its own (:mod:`fleet.netns`)."""
        return self.link_via == "netns"

    def world_settings(self, run: str) -> WorldSettings:
        """The world process's settings in run ``run``: ``world`` with this launch's robots, folder and policy."""
        return replace(self.world, run=run, robots=self.robots, out=self.out, policy=self.policy)

    def robot_settings(self, run: str, robot: int) -> RobotSettings:
        """Robot ``robot``'s settings in run ``run``: ``robot`` with its id, the policy and its speed."""
        speed = self.speeds[robot % len(self.speeds)] if self.speeds else 0.0
        return replace(self.robot, run=run, robot=robot, policy=self.policy, speed=speed)


class Fleet:
    """One run's processes on this host and the Zenoh session the launcher watches them with."""

    def __init__(self, launch: Launch) -> None:
        self.launch = launch
        self.run = msg.check_run_name(launch.run or f"up-{uuid.uuid4().hex[:8]}")
        if launch.connect:
            self.endpoints = list(launch.connect)
            self.node = Node(make_config("client", connect=self.endpoints))
        else:
            listen = launch.listen or [f"tcp/127.0.0.1:{free_port()}"]
            self.node = Node(make_config("router", listen=listen))
            self.endpoints = [ep.replace("0.0.0.0", "127.0.0.1") for ep in listen]
        self.children: list[Child] = []
        self.logs = launch.out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.kills: list[dict] = []
        self.world_eps: list[str] = []  # the endpoints the world process listens on (the robots connect to them)
        self.proto = "tcp"  # the Zenoh link between the robots and the world
        self.plane: netns.Plane | None = None  # the robots' namespaces and veths, with --link-via netns
        self.plane_stats: dict[str, dict] = {}  # their qdiscs' counters, read just before they are removed
        self.world_env: dict[str, str] | None = None  # what the world's environment adds (restarts too)
        self.lease_s: float | None = None  # the world's and robots' Zenoh lease where it is not the default
        self.restarts: list[dict] = []
        self.stopping = False  # the launcher asked the world to end the run
        self.next_stop = 0.0  # when that stop is sent again (the world may not have subscribed yet)
        self.relays: dict[int, Child] = {}  # robot id -> its link relay
        self.dashboard: Child | None = None  # serves until stopped: it has no reason to end with the run
        self.started: float | None = None  # when the world's first status arrived: the run is on
        self.ended_after_world: list[int] = []  # robots still running when the world ended, then exited 0
        self.partitions: list[dict] = [{"robot": p.robot, "start_s": p.start_s, "seconds": p.seconds,
                                        "mode": "link down" if launch.in_netns else "cut" if p.cut else "stall",
                                        "began_s": None, "healed_s": None} for p in launch.partitions]
        self.node.subscribe(msg.key(self.run, "world", "status"), "status")
        self.node.subscribe(msg.key(self.run, "world", "result"), "result")
        self.node.subscribe(msg.key(self.run, "control"), "control")
        self.node.watch_liveliness(msg.key(self.run, "alive", "robot", "*"), "alive")

    def spawn(self, name: str, cmd: list[str], robot: int | None = None, env: dict[str, str] | None = None) -> Child:
        """Start one child, its output in ``logs/<name>.log``; only ``env`` adds a dashboard token to it."""
        log = self.logs / f"{name}.log"
        child_env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV} | (env or {})
        child = Child(name, robot, spawn(cmd, log, child_env), log)
        self.children.append(child)
        return child

    def start(self) -> None:
        la = self.launch
        # Every generated value goes as --name=value (a run name may start with '-'), the
        # dashboard's token through the environment (no option parser sees it, nor does ps).
        # The dashboard starts first: one that cannot serve stops the run before it begins.
        if la.dashboard_port is not None:
            token = os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(12)
            dash = self.spawn("dashboard", python_module("fleet.dashboard", *settings_argv(WatchSettings(
                run=self.run, connect=self.endpoints, port=la.dashboard_port))), env={TOKEN_ENV: token})
            self.await_dashboard(dash, la.dashboard_port)
            self.dashboard = dash
            print(f"fleet: dashboard on http://127.0.0.1:{la.dashboard_port}/?token={quote(token, safe='')} "
                  f"(the token guards kill and add)", file=sys.stderr, flush=True)
        # The Foxglove bridge starts next, and the world and robots while it imports: they take longer to
        # begin stepping than it takes to serve, so it misses nothing and adds no start-up time.
        fox = None
        if la.foxglove_port is not None:
            fox = self.spawn("foxglove", python_module("fleet.live", *settings_argv(LiveSettings(
                run=self.run, connect=self.endpoints, map=la.map or None, foxglove=la.foxglove_port,
                until_done=True))))
        # The world listens on a port of its own and the robots connect to it directly: one
        # hop per message instead of two through the router. The world also joins the
        # launcher's router, through which the launcher and 'fleet kill/join' reach the run.
        # With a link spec the robots connect to a relay each, which forwards to the world's port. In
        # namespaces (--link-via netns) the world listens on its port at each veth's host end instead, and
        # each robot connects across its own veth pair (plain TCP: the kernel drops packets, TCP resends them).
        proto = self.proto = la.link.transport if la.link is not None and la.relayed else "tcp"
        port = free_port()
        if la.in_netns:
            self.plane = netns.Plane(la.robots, la.link)
            self.plane.build()
            self.world_eps = self.plane.endpoints(proto, port)
        else:
            self.world_eps = [f"{proto}/127.0.0.1:{port}"]
        env = self.link_tls() if proto == "quic" else None
        self.world_env = env
        lossy = la.link is not None and la.link.loss > 0
        self.lease_s = LOSSY_LEASE_S if lossy else None
        self.world = self.spawn("world", self.world_command(), env=env)
        for u in range(la.robots):
            if la.relayed:
                ep = self.spawn_relay(u, proto, self.world_eps[0])
            else:
                ep = self.plane.endpoint(u, proto, port) if self.plane else self.world_eps[0]
            cmd = python_module("fleet.robot_node", *settings_argv(la.robot_settings(self.run, u)),
                                *option_words(connect=[ep], lease=self.lease_s))
            self.spawn(f"robot-{u}", self.plane.command(u, cmd) if self.plane else cmd, robot=u, env=env)
        if fox is not None:
            from fleet.live import ready_key

            self.await_token(fox, ready_key(self.run, fox.proc.pid), f"the Foxglove server on port {la.foxglove_port}")
            print(f"fleet: Foxglove live on ws://127.0.0.1:{la.foxglove_port} (Foxglove: Open connection, "
                  f"Foxglove WebSocket)", file=sys.stderr, flush=True)
        self.write_info()

    def link_tls(self) -> dict[str, str]:
        """The environment that gives the world and robots TLS files for their ``quic/`` links.

        A ``FLEET_LINK_TLS`` already set names them, and with ``FLEET_SECURITY`` the security set's own serve
        (its mutual TLS then covers the QUIC links too); otherwise a throwaway CA and certificate for this run
        only (``DIR/link-tls``): QUIC always encrypts, and these links are local test links.
        """
        from fleet.security import from_env

        security = from_env()
        if os.environ.get(LINK_TLS_ENV) or (security is not None and security.tls):
            return {}
        from fleet.security import make_test_set

        return {LINK_TLS_ENV: str(make_test_set(self.launch.out / "link-tls", hosts=["127.0.0.1", "localhost"]))}

    def world_command(self, resume: Path | None = None) -> list[str]:
        """The world process's command line (``resume``: a restart from this saved state)."""
        world = replace(self.launch.world_settings(self.run), resume=resume)
        return python_module("fleet.world_node", *settings_argv(world),
                             *option_words(listen=self.world_eps, connect=self.endpoints, lease=self.lease_s))

    def spawn_relay(self, robot: int, proto: str, world_ep: str) -> str:
        """Start robot ``robot``'s link relay to ``world_ep``; the endpoint the robot connects to instead."""
        ep = f"{proto}/127.0.0.1:{free_port()}"
        spec = self.launch.link or LinkSpec()
        cut = any(p.robot == robot and p.cut for p in self.launch.partitions)
        self.relays[robot] = self.spawn(f"link-{robot}", python_module("fleet.link", *settings_argv(LinkSettings(
            listen=ep, to=world_ep, spec=spec.text(), seed=self.launch.link_seed * 1009 + robot, cut=cut))))
        return ep

    def partition_step(self, running: float, heal_only: bool = False) -> None:
        """Stall (or cut) and heal the robots' links as ``--partition`` says, ``running`` seconds into the run
        (``heal_only``: the run has ended, no partition begins)."""
        for part in self.partitions:
            begins = part["began_s"] is None and running >= part["start_s"] and not heal_only
            heals = part["began_s"] is not None and part["healed_s"] is None and \
                running >= part["start_s"] + part["seconds"]
            if begins and self.set_link(part["robot"], up=False):
                part["began_s"] = round(running, 3)
                self.say(f"partition: robot {part['robot']}'s link {part['mode']} for {part['seconds']:g} s")
            elif heals and self.set_link(part["robot"], up=True):
                part["healed_s"] = round(running, 3)
                self.say(f"partition: robot {part['robot']}'s link healed")

    def set_link(self, robot: int, up: bool) -> bool:
        """Heal (``up``) or partition robot ``robot``'s link: its veth end up or down, or a signal to its relay
        (SIGUSR2 heals, SIGUSR1 stalls or cuts); whether it was done (a relay that has ended cannot be)."""
        if self.plane is not None:
            try:
                self.plane.set_up(robot, up)
            except netns.NetnsError as exc:
                log.warning(f"fleet: {exc}")
                return False
            return True
        relay = self.relays.get(robot)
        if relay is None or relay.proc.poll() is not None:
            return False
        relay.proc.send_signal(signal.SIGUSR2 if up else signal.SIGUSR1)
        return True

    def link_record(self) -> dict:
        """How the links were emulated, for the results: the mechanism, the spec, each relay's counters."""
        relays = {}
        for robot, child in self.relays.items():
            with contextlib.suppress(OSError):
                for line in child.log.read_text(errors="replace").splitlines():
                    if line.startswith('{"link_stats"'):
                        relays[str(robot)] = json.loads(line)["link_stats"]
        spec = self.launch.link or LinkSpec()
        if self.launch.in_netns:
            return {"mechanism": netns.MECHANISM, "spec": spec.text(), "transport": self.proto,
                    "qdisc": " ".join(netns.qdisc(self.launch.link)) or None, "links": self.plane_stats}
        return {"mechanism": MECHANISM, "spec": spec.text(), "transport": spec.transport,
                "seed": self.launch.link_seed, "relays": relays}

    def robot_stats(self) -> dict[str, dict]:
        """Each robot process's own account (its last ``robot_stats`` line): ticks, round trips, returns."""
        out: dict[str, dict] = {}
        for child in self.children:
            if child.robot is None:
                continue
            with contextlib.suppress(OSError, ValueError):
                for line in child.log.read_text(errors="replace").splitlines():
                    if line.startswith('{"robot_stats"'):
                        st = json.loads(line)["robot_stats"]
                        out[str(child.robot)] = {k: v for k, v in st.items() if k != "rtt_ms"}
        return out

    def check_start(self, world: bool = False) -> None:
        """Raise :class:`ChildFailed` if a child died while the run was starting.

        A robot that exits 0 has finished a (very short) run; one that the launcher killed is a
        fault it injected; the dashboard has no reason to end at all. The world counts only with
        ``world``: one that ends a short run at once exits 1 too, so only a missing result says
        that it failed.
        """
        if self.stopping:
            return
        for c in self.children:
            rc = c.proc.poll()
            if rc is None or c.killed_by_launcher or (c.is_world and not world) or (rc == 0 and c.robot is not None):
                continue
            raise ChildFailed(f"{c.failure()}\nthe run could not start: stopping it")

    def await_dashboard(self, dash: Child, port: int) -> None:
        """Block until the dashboard answers on its port, as itself (its pid: not another server there)."""
        deadline = time.monotonic() + DASHBOARD_START_S
        while True:
            self.check_start()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=1.0)
            try:
                conn.request("GET", "/api/health")
                body = json.loads(conn.getresponse().read())
                if isinstance(body, dict) and body.get("pid") == dash.proc.pid:
                    return
            except (OSError, ValueError, http.client.HTTPException):
                pass  # not listening yet, or not our dashboard
            finally:
                conn.close()
            if time.monotonic() > deadline:
                raise ChildFailed(f"the dashboard did not answer on port {port} within {DASHBOARD_START_S:.0f} s; "
                                  f"see {dash.log}")
            time.sleep(0.1)

    def await_token(self, child: Child, key: str, what: str) -> None:
        """Block until ``child`` declares the liveliness token ``key`` (it serves), or fail if it dies first."""
        deadline = time.monotonic() + DASHBOARD_START_S
        while not self.node.alive_tokens(key, timeout=0.5):
            self.check_start()
            if time.monotonic() > deadline:
                raise ChildFailed(f"{what} did not start within {DASHBOARD_START_S:.0f} s; see {child.log}")
            time.sleep(0.1)

    def write_info(self) -> None:
        live = {c.name: c.proc.pid for c in self.children if c.proc.poll() is None}
        (self.launch.out / "fleet.json").write_text(json.dumps({"run": self.run, "connect": self.endpoints,
                                                                "pids": live}, indent=2))

    def restart_world(self, coverage: float, elapsed: float) -> bool:
        """Start the world again from its saved state, if it died by a signal; whether it was restarted."""
        rc = self.world.proc.returncode
        state = self.launch.out / "world_state.npz"
        if rc is None or rc >= 0 or len(self.restarts) >= self.launch.world_restarts or not state.exists():
            return False
        self.restarts.append({"pid": self.world.proc.pid, "signal": signal.Signals(-rc).name, "coverage": coverage,
                              "elapsed_s": elapsed})
        self.world = self.spawn(f"world-{len(self.restarts)}", self.world_command(resume=state), env=self.world_env)
        self.say(f"world process died ({signal.Signals(-rc).name}); restarted from {state} "
                 f"(pid {self.world.proc.pid})")
        self.write_info()
        return True

    def robot_child(self, robot: int) -> Child | None:
        return next((c for c in self.children if c.robot == robot and c.proc.poll() is None), None)

    def sigkill(self, robot: int, why: str, coverage: float, elapsed: float) -> None:
        child = (self.world if self.world.proc.poll() is None else None) if robot == WORLD else self.robot_child(robot)
        if child is None:
            return
        os.kill(child.proc.pid, signal.SIGKILL)
        child.killed_by_launcher = True
        self.kills.append({"robot": robot, "pid": child.proc.pid, "why": why, "coverage": coverage,
                           "elapsed_s": elapsed})
        self.say(f"SIGKILL {'the world' if robot == WORLD else f'robot {robot}'} (pid {child.proc.pid}): {why}")

    def say(self, text: str) -> None:
        if not self.launch.quiet:
            log.info(f"fleet: {text}")

    def watch(self) -> dict | None:
        """Follow the run until the world process ends; the world's result, if it sent one."""
        result = None
        bar = _Progress(self.launch.quiet)
        coverage = 0.0
        while self.world.proc.poll() is None or self.restart_world(coverage, self.running()):
            item = self.node.inbox.get(timeout=0.05)
            started = self.started
            if started is None:
                self.check_start()
            running = self.running()
            if self.launch.timeout_s and running > self.launch.timeout_s:
                self.say(f"time limit of {self.launch.timeout_s:.0f} s reached, stopping")
                self.node.put(msg.key(self.run, "control"), msg.Control("stop"), must_arrive=True)
                self.launch.timeout_s = 0.0
            if started is not None:
                self.partition_step(running)
            if self.stopping and time.monotonic() >= self.next_stop:
                self.stop()
            for rule in self.launch.kills:
                if started is not None and not rule.done and rule.due(coverage, running):
                    rule.done = True
                    self.sigkill(rule.robot, f"--kill at coverage {coverage:.1%}, {running:.1f} s", coverage, running)
            if item is None:
                continue
            try:
                if item.tag == "status":
                    st = msg.decode(item.payload, msg.Status)
                    coverage = st.coverage
                    self.started = self.started or time.monotonic()
                    bar.update(st)
                elif item.tag == "result":
                    result = msg.decode(item.payload, msg.Result).metrics
                elif item.tag == "control":
                    c = msg.decode(item.payload, msg.Control)
                    if c.command == "kill":
                        self.sigkill(c.robot, "fleet kill", coverage, running)
                elif item.tag == "alive":
                    rid = msg.key_id(item.key, "alive/robot")
                    self.say(f"robot {rid} {'up' if item.alive else 'gone'}")
            except msg.MessageError:
                continue
        bar.close()
        deadline = time.monotonic() + 1.0
        while result is None and time.monotonic() < deadline:
            item = self.node.inbox.get(timeout=0.05)
            if item is not None and item.tag == "result":
                result = msg.decode(item.payload, msg.Result).metrics
        if result is None and self.started is None:
            self.check_start(world=True)  # the world died before the run began: say why, stop the robots at once
        return result

    def running(self) -> float:
        """Seconds since the run began (the world's first status); 0 before."""
        return 0.0 if self.started is None else time.monotonic() - self.started

    def linger(self, grace_s: float = END_GRACE_S) -> bool:
        """After the world ended the run: heal partitioned links on schedule and tell robots still running that
        the run is over, then give them ``grace_s``; whether any robot was still running.

        A robot whose link was partitioned past the end of the run never got the world's done tick, and the
        world is gone when its link heals. The launcher then opens a Zenoh session of its own on the world's
        endpoint (the port its relay forwards to), so the robot's session reconnects to it, and repeats a
        ``stop`` there: the robot ends as after any stop, exit 0 with its stats line. After Ctrl-C the wait
        is :data:`INTERRUPT_GRACE_S` at most (then SIGTERM): the user is waiting.
        """
        robots = [c for c in self.children if c.robot is not None and c.proc.poll() is None]
        if not robots or self.started is None:
            return False
        running = self.running()
        heals = [p["start_s"] + p["seconds"] for p in self.partitions
                 if p["began_s"] is not None and p["healed_s"] is None]
        wait = min(max([h - running for h in heals], default=0.0), HEAL_WAIT_S) + grace_s + (self.lease_s or LEASE_S)
        if self.stopping:
            wait = min(wait, INTERRUPT_GRACE_S)
        deadline = time.monotonic() + wait
        stand_in: Node | None = None
        next_stop = 0.0
        try:
            while any(c.proc.poll() is None for c in robots) and time.monotonic() < deadline:
                self.partition_step(self.running(), heal_only=True)
                if stand_in is None:
                    stand_in = self.stand_in()
                if stand_in is not None and time.monotonic() >= next_stop:
                    stand_in.put(msg.key(self.run, "control"), msg.Control("stop"), must_arrive=True)
                    next_stop = time.monotonic() + STOP_EVERY_S
                with contextlib.suppress(subprocess.TimeoutExpired):
                    next(c for c in robots if c.proc.poll() is None).proc.wait(timeout=0.1)
        finally:
            if stand_in is not None:
                stand_in.close()
        self.ended_after_world = sorted(c.robot for c in robots if c.proc.poll() == 0 and c.robot is not None)
        return True

    def stand_in(self) -> Node | None:
        """A Zenoh session listening on the ended world's endpoints (``None`` if it cannot: a port is taken)."""
        tls = (self.world_env or {}).get(LINK_TLS_ENV)
        try:
            return Node(make_config("peer", listen=self.world_eps, link_tls=tls, lease_s=self.lease_s))
        except Exception as exc:  # zenoh raises its own error type for a listener it cannot open
            log.warning(f"fleet: cannot listen on the world's endpoints {', '.join(self.world_eps)} after the run: "
                        f"{exc}")
            return None

    def stop(self) -> None:
        """Ask the world to end the run (it still writes its results); :meth:`watch` asks again every
        :data:`STOP_EVERY_S` until the world has ended: a stop published before the world process has
        subscribed (a Ctrl-C while it starts) reaches no one, and the run would go on to its end."""
        self.stopping = True
        self.next_stop = time.monotonic() + STOP_EVERY_S
        self.node.put(msg.key(self.run, "control"), msg.Control("stop"), must_arrive=True)

    def reap(self, grace_s: float = END_GRACE_S, ended: bool = False) -> None:
        """Wait for every child; SIGTERM, then SIGKILL, whatever is still running; the dashboard and the link
        relays last, at once (they never end by themselves, and the robots need the relays until they have
        gone). ``ended``: the world ended the run, so robots still running are told so first (:meth:`linger`)."""
        servers = [*([self.dashboard] if self.dashboard else []), *self.relays.values()]
        if ended and grace_s > 0 and self.linger(grace_s):
            grace_s = 0.0  # the robots had their grace
        reap([c.proc for c in self.children if all(c is not x for x in servers)], grace_s)
        reap([c.proc for c in servers], 0.0)

    def close(self) -> None:
        self.node.close()

    def remove_links(self) -> None:
        """Read the robots' qdisc counters, then delete their namespaces and veths (every child has ended)."""
        if self.plane is not None:
            self.plane_stats = self.plane.stats()
            self.plane.remove()


class _Progress:
    """A tqdm coverage bar fed by the world's status messages (terminal only)."""

    def __init__(self, quiet: bool) -> None:
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=100, unit="%", desc="coverage", file=sys.stderr, leave=False)

    def update(self, st: msg.Status) -> None:
        if self.bar is not None:
            self.bar.n = min(round(100 * st.coverage), 100)
            self.bar.set_postfix_str(f"step {st.step}, robots {len(st.alive)}", refresh=False)
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def up(launch: Launch) -> tuple[int, dict]:
    """Run a whole fleet; (exit code, metrics with every process's PID and exit status)."""
    launch.out.mkdir(parents=True, exist_ok=True)
    fleet = Fleet(launch)
    result = None
    interrupted = False
    grace_s = END_GRACE_S
    try:
        fleet.say(f"run {fleet.run} on {', '.join(fleet.endpoints)}; logs in {fleet.logs}/")
        fleet.start()
        try:
            result = fleet.watch()
        except KeyboardInterrupt:
            interrupted = True
            fleet.say("interrupted: stopping the fleet")
            fleet.stop()
            result = fleet.watch()
            if fleet.started is None:
                grace_s = 0.0  # stopped before the run began: no robot has a run to finish, stop them at once
    except ChildFailed:
        grace_s = 0.0  # nothing to wait for: stop the other children at once
        raise
    finally:
        try:
            fleet.reap(grace_s, ended=result is not None)
            fleet.close()
        finally:
            fleet.remove_links()  # after the reaping: no process of the run is left in a namespace
    metrics_path = launch.out / "metrics.json"
    if result is None and metrics_path.exists():
        result = json.loads(metrics_path.read_text())
    if result is None:
        world = getattr(fleet, "world", None)
        rc = world.proc.returncode if world else None
        raise RuntimeError(f"the world process ended (exit {rc}) without results; see {fleet.logs}/")
    result["run"] = fleet.run
    result["processes"] = [c.record() for c in fleet.children]
    result["kills"] = fleet.kills
    result["world_restarts"] = fleet.restarts
    result["robot_stats"] = fleet.robot_stats()
    if launch.relayed or launch.in_netns:
        result["link"] = fleet.link_record()
        result["partitions"] = fleet.partitions
        result["ended_after_world"] = fleet.ended_after_world
    report.write_metrics(launch.out, result)
    if interrupted:
        return 130, result
    if result.get("reason") == "no_robots":
        fleet.say("every robot died before the exploration was complete")
        return 1, result
    return (0 if result.get("reason") in ("coverage", "no_reachable_frontier") else 1), result
