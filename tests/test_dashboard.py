"""The live dashboard against a real fleet: real processes, real Zenoh, a real HTTP + websocket client."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import aiohttp
import pytest

from fleet.launcher import END_GRACE_S
from fleet.options import TOKEN_ENV
from fleet.transport import free_port

from .conftest import FLEET


async def watch(port: int, token: str) -> dict:
    base = f"http://127.0.0.1:{port}"
    async with aiohttp.ClientSession() as s:
        for _ in range(150):
            try:
                page = await s.get(base + "/")
                break
            except aiohttp.ClientError:
                await asyncio.sleep(0.2)
        html = await page.text()
        async with s.ws_connect(base + "/ws") as ws:
            init = await ws.receive_json()
            first = last = None
            poses: set[tuple[int, int, int]] = set()
            for _ in range(40):
                u = await ws.receive_json()
                poses |= {(r["id"], *r["pose"]) for r in u["robots"]}
                if u["status"]:
                    first = first or u
                    last = u
            denied = await s.post(base + "/api/kill/1")
            killed = await s.post(base + "/api/kill/1", headers={"X-Fleet-Token": token})
            gone = False
            for _ in range(100):
                u = await ws.receive_json()
                if any(r["id"] == 1 and not r["alive"] for r in u["robots"]):
                    gone = True
                    break
        return {"page": page.status, "html": html, "init": init, "first": first, "last": last, "poses": poses,
                "denied": denied.status, "killed": killed.status, "gone": gone}


@pytest.mark.slow
@pytest.mark.e2e
def test_dashboard_shows_a_live_fleet_and_kills_a_robot(tmp_path: Path) -> None:
    ep, port, token = f"tcp/127.0.0.1:{free_port()}", free_port(), "t0ken"
    fleet = subprocess.Popen([*FLEET, "up", "--map", "office", "--clock", "realtime", "--speeds", "20", "--run",
                              "dashtest", "--listen", ep, "--timeout", "25", "--out", str(tmp_path / "run"), "--json",
                              "--quiet", "--no-plot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dash = subprocess.Popen([*FLEET, "watch", "--run", "dashtest", "--connect", ep, "--port", str(port), "--token",
                             token], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = asyncio.run(asyncio.wait_for(watch(port, token), timeout=120))
        fleet.send_signal(signal.SIGINT)  # the dashboard has shown all it must; Ctrl-C ends the run with its results
        out, err = fleet.communicate(timeout=120)
        assert dash.poll() is None  # still serving after the run ended
    finally:
        for p in (fleet, dash):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=20)
    assert seen["page"] == 200 and "<canvas" in seen["html"]
    assert seen["init"]["shape"] == [250, 250]
    assert len({p for p in seen["poses"] if p[0] == 0}) > 3  # robot 0 moved
    assert seen["last"]["status"]["coverage"] > seen["first"]["status"]["coverage"]  # coverage rose
    assert seen["last"]["frontiers"]
    assert seen["denied"] == 403 and seen["killed"] == 200 and seen["gone"]
    r = json.loads(out.strip().splitlines()[-1])
    robot1 = next(p for p in r["processes"] if p["name"] == "robot-1")
    assert robot1["signal"] == "SIGKILL"  # the dashboard's kill reached the robot process
    assert any(e["event"] == "died" and e["robot"] == 1 for e in r["events"])
    assert dash.returncode == 0  # the dashboard outlives the run and stops cleanly on SIGTERM


def request(method: str, url: str, token: str = "") -> tuple[int, dict]:
    """One HTTP request straight to the dashboard (no proxy); the status and the JSON body."""
    headers = {"X-Fleet-Token": token} if token else {}
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(urllib.request.Request(url, method=method, headers=headers), timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.slow
@pytest.mark.e2e
def test_token_and_run_name_that_start_with_a_dash_reach_the_dashboard_and_robots(tmp_path: Path) -> None:
    """Such values once read as missing option values; now the token travels in the environment (and stays
    out of the dashboard's command line) and the run name as --run=VALUE."""
    port, token, run, out = free_port(), "-t0ken", "-dashrun", tmp_path / "run"
    base = f"http://127.0.0.1:{port}"
    fleet = subprocess.Popen([*FLEET, "up", "--map", "office", "--clock", "realtime", "--speeds", "20", f"--run={run}",
                              "--dashboard", str(port), "--timeout", "10", "--out", str(out), "--json", "--quiet",
                              "--no-plot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, TOKEN_ENV: token})
    try:
        deadline = time.monotonic() + 120
        killed = 0
        while killed != 200:  # the dashboard answers, then robot 1's liveliness reaches it
            assert fleet.poll() is None and time.monotonic() < deadline, "the dashboard never killed robot 1"
            try:
                killed, _ = request("POST", f"{base}/api/kill/1", token)
            except OSError:  # not listening yet
                time.sleep(0.1)
                continue
            if killed == 404:  # up, but robot 1 is not alive there yet
                time.sleep(0.1)
            else:
                assert killed == 200, killed
        health = request("GET", f"{base}/api/health")[1]
        assert health["run"] == run
        assert request("POST", f"{base}/api/kill/0", "t0ken")[0] == 403
        dash_cmdline = Path(f"/proc/{health['pid']}/cmdline").read_bytes().split(b"\0")
        assert f"--run={run}".encode() in dash_cmdline and token.encode() not in b" ".join(dash_cmdline)
        fleet.send_signal(signal.SIGINT)  # all is checked but the results: Ctrl-C ends the run with them
        interrupted = time.monotonic()
        stdout, stderr = fleet.communicate(timeout=120)
        # The dashboard never ends by itself: the launcher stops it once the world and robots have ended,
        # instead of waiting its grace for it as for a robot (which once added 10 s to every such run).
        assert time.monotonic() - interrupted < END_GRACE_S
    finally:
        if fleet.poll() is None:
            fleet.kill()
            fleet.wait(timeout=20)
    assert f"?token={token}" in stderr
    r = json.loads(stdout.strip().splitlines()[-1])
    assert r["run"] == run
    procs = {p["name"]: p for p in r["processes"]}
    assert procs["robot-1"]["signal"] == "SIGKILL"  # the kill with the '-' token reached the robot
    assert next(x for x in r["robots"] if x["robot"] == 0)["path_length"] > 0  # robot 0 explored in run -dashrun
    assert procs["dashboard"]["exit_code"] is not None


@pytest.mark.slow
def test_up_fails_at_once_when_the_dashboard_port_is_taken(tmp_path: Path) -> None:
    out = tmp_path / "busy"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        p = subprocess.run([*FLEET, "up", "--map", "office", "--dashboard", str(port), "--out", str(out), "--quiet"],
                           capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert f"cannot serve on 127.0.0.1:{port}: Address already in use" in p.stderr
    assert "dashboard" in p.stderr and "could not start" in p.stderr and "Traceback" not in p.stderr
    assert not (out / "logs" / "world.log").exists()  # it stopped before starting the world or any robot


def browser_missing() -> str:
    import shutil

    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[dev]')"
    for exe in ("chromium", "chromedriver"):
        if shutil.which(exe) is None:
            return f"{exe} is not installed (Debian: apt-get install chromium chromium-driver; .ci/run does it)"
    return ""


@pytest.mark.skipif(bool(browser_missing()), reason=browser_missing() or "ok")
@pytest.mark.slow
@pytest.mark.e2e
def test_dashboard_in_a_headless_browser(tmp_path: Path) -> None:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    ep, port, token = f"tcp/127.0.0.1:{free_port()}", free_port(), "br0wser"
    fleet = subprocess.Popen([*FLEET, "up", "--map", "office", "--robots", "3", "--clock", "realtime", "--speeds",
                              "15", "--run", "browsertest", "--listen", ep, "--timeout", "30", "--out",
                              str(tmp_path / "run"), "--json", "--quiet", "--no-plot"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dash = subprocess.Popen([*FLEET, "watch", "--run", "browsertest", "--connect", ep, "--port", str(port),
                             "--token", token], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1100,720"):
        opts.add_argument(arg)
    opts.binary_location = shutil_which("chromium")
    driver = webdriver.Chrome(service=Service(shutil_which("chromedriver")), options=opts)
    try:
        for _ in range(100):
            try:
                driver.get(f"http://127.0.0.1:{port}/?token={token}")
                break
            except Exception:  # the server is not up yet
                time.sleep(0.2)
        wait = WebDriverWait(driver, 60)

        def coverage() -> float:
            return float(driver.execute_script("return document.body.dataset.coverage || 0"))

        wait.until(lambda d: coverage() > 0)
        before = coverage()
        wait.until(lambda d: coverage() > before + 0.02)  # coverage rises on the page
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "button.kill")) == 3)
        pose0 = driver.find_element(By.CSS_SELECTOR, "#robot-0 .pose").text
        wait.until(lambda d: d.find_element(By.CSS_SELECTOR, "#robot-0 .pose").text != pose0)  # robots move
        driver.save_screenshot(str(tmp_path / "dashboard.png"))
        driver.find_element(By.CSS_SELECTOR, 'button.kill[data-robot="2"]').click()
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "button.kill")) == 2)  # robot 2 shown dead
        fleet.send_signal(signal.SIGINT)  # the page has shown all it must; Ctrl-C ends the run with its results
        out, err = fleet.communicate(timeout=120)
    finally:
        driver.quit()
        for p in (fleet, dash):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=20)
    r = json.loads(out.strip().splitlines()[-1])
    assert next(p for p in r["processes"] if p["name"] == "robot-2")["signal"] == "SIGKILL"
    assert (tmp_path / "dashboard.png").stat().st_size > 10_000
    shot = Path(os.environ.get("FLEET_DASHBOARD_SCREENSHOT", ""))
    if shot.name:  # how the README's screenshot is made
        shot.write_bytes((tmp_path / "dashboard.png").read_bytes())


def shutil_which(name: str) -> str:
    import shutil

    return shutil.which(name) or name
