"""The recording seen in a browser: `roadcal view --web` serves a real run's recording with rerun-sdk's bundled
web viewer on 127.0.0.1; headless Debian Chromium (playwright, the system executable, WebGL through
SwiftShader) opens it, the viewer's own state names the recording and its entity paths, it has not
panicked, and the screenshot shows the scene (terrain and road pixels), not the empty welcome screen."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from sim.loop.record import CLASS_COLORS
from sim.world.types import LABEL_ROAD, LABEL_TERRAIN
from tools.cli import EXIT_BAD_INPUT, main

CHROMIUM = "/usr/bin/chromium"  # Debian's package (.ci/run installs it); playwright's own download cannot work here
CHROMIUM_ARGS = ["--enable-unsafe-swiftshader", "--no-sandbox", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-gpu-sandbox"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4/IPv6 addresses with a socket listening on `port` (Linux /proc/net/tcp*, state 0A)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, hex_port = local.split(":")
                if state == "0A" and int(hex_port, 16) == port:
                    found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]) if len(addr) == 8
                              else addr)
    return found


def _scene_fraction(png) -> float:
    """Share of pixels near the terrain or road colour of the recording's scene meshes."""
    rgb = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    near = np.zeros(rgb.shape[:2], bool)
    for label in (LABEL_TERRAIN, LABEL_ROAD):
        near |= np.abs(rgb - np.array(CLASS_COLORS[label], np.int16)).max(axis=2) <= 40
    return float(near.mean())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("web") / "run"
    assert main(["run", "straight", "--duration", "2", "--quiet", "--out", str(out)]) == 0
    return out


@pytest.fixture
def ctrl_c_reaches_children():
    """Ctrl-C handled in this process while the test runs, so the servers it starts get Ctrl-C's default at
    exec. A shell that starts the suite in the background (`.ci/run &`) ignores SIGINT for it, children
    inherit an ignored signal, and Python then never raises KeyboardInterrupt: the tests' SIGINT was lost."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.mark.usefixtures("ctrl_c_reaches_children")
def test_the_served_recording_loads_in_headless_chromium(run_dir, tmp_path):
    from playwright.sync_api import sync_playwright

    web_port, grpc_port = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "view", "--web", str(run_dir), "--web-port",
                             str(web_port), "--grpc-port", str(grpc_port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # printed once both servers listen
        assert line.startswith(f"serving {run_dir / 'recording.rrd'} at http://127.0.0.1:{web_port}/?url="), line
        url = line.split(" at ")[1].split()[0]
        # every server roadcal started listens on the loopback address only
        assert _listening_addresses(web_port) == {"127.0.0.1"}
        assert _listening_addresses(grpc_port) == {"127.0.0.1"}
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url + "&renderer=webgl")
            page.wait_for_function("() => window._handle !== undefined", timeout=30_000)
            deadline, state = time.monotonic() + 40, b""
            while time.monotonic() < deadline:
                assert not page.evaluate("() => window._handle.has_panicked()")
                # the viewer's encoded GetStateResponse: its recordings and its views' entity paths
                state = bytes(page.evaluate("() => Array.from(window._handle.viewer_state())"))
                if b"recording_id=straight-42" in state and b"/plots/yaw" in state:
                    break
                time.sleep(0.5)
            assert b"recording_id=straight-42" in state, state[:300]
            for entity in (b"/site", b"/plots/roll", b"/plots/pitch", b"/plots/yaw", b"/plots/err_deg"):
                assert entity in state, entity
            time.sleep(1.5)  # a few frames for the 3-D view to draw the scene
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            assert not page.evaluate("() => window._handle.has_panicked()")
            browser.close()
        # the default blueprint opens on the site: terrain and road fill a good part of the window
        assert _scene_fraction(shot) > 0.15, shot
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "Traceback" not in err
    assert _listening_addresses(web_port) == set() and _listening_addresses(grpc_port) == set()


def test_view_without_a_display_says_so_in_one_line(run_dir):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "view", str(run_dir)], env=env,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == EXIT_BAD_INPUT
    assert proc.stderr.count("\n") == 1 and "panic" not in proc.stderr.lower()
    assert "no display" in proc.stderr and "roadcal view --web" in proc.stderr


@pytest.mark.usefixtures("ctrl_c_reaches_children")
def test_run_serve_web_serves_on_loopback_until_ctrl_c_and_still_writes_the_file(tmp_path):
    from sim.loop.record import read_recording

    web_port, grpc_port = _free_port(), _free_port()
    out = tmp_path / "live"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "straight", "--duration", "1", "--quiet",
                             "--serve-web", "--web-port", str(web_port), "--grpc-port", str(grpc_port),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()  # before the run starts: the URL to open while it runs
        assert first.startswith(f"web viewer (live): http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F"
                                f"127.0.0.1%3A{grpc_port}%2Fproxy"), first
        lines = []
        while not (lines and lines[-1].startswith("the web viewer keeps the run at http://127.0.0.1:")):
            lines.append(proc.stdout.readline())  # the run's summary, then the viewer stays up
            assert lines[-1] and len(lines) < 20, lines
        assert _listening_addresses(web_port) == {"127.0.0.1"} and _listening_addresses(grpc_port) == {"127.0.0.1"}
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "Traceback" not in err
    entities, blueprints = read_recording(out / "recording.rrd")  # the file sink still gets everything
    assert entities["/site/vehicles"]["temporal"] == 10 and blueprints == 1
    assert _listening_addresses(web_port) == set() and _listening_addresses(grpc_port) == set()
