"""Screenshots of a run's recording in the rerun web viewer, at three times, with headless Chromium.

Usage (from the repository root, after ``densnav demo --out runs/shots --rollouts 64``)::

    python docs/screenshots/take.py runs/shots --out docs/screenshots

It serves ``RUN_DIR/recording.rrd`` with the installed rerun-sdk's web viewer on 127.0.0.1
(``rerun --serve-web``, free ports), opens it in headless Chromium through the DevTools
protocol, and for each time types it into the time panel's time field (the served viewer takes
no time from its address), waits until the page shows the recording and two screenshots in a
row are identical, and writes ``viewer-t<T>s.png`` (reduced to a 256-colour palette so each
file stays well under 300 KB). Nothing leaves the machine: every server is on loopback.

Needs ``chromium`` (``apt-get install -y chromium``) and the ``websockets`` package. The
screenshots and what they show are described in ``docs/recording.md``.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from websockets.sync.client import connect

from densnav.recording_reader import read_recording
from densnav.replay import find_recording, plan_viewer

CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio",
                  "--no-first-run", "--disable-extensions", "--disable-background-networking")


class DevTools:
    """A minimal Chrome DevTools Protocol client on one page (flattened session)."""

    def __init__(self, ws_url: str) -> None:
        self.ws = connect(ws_url, max_size=64 * 2**20, open_timeout=30)
        self.next_id = 0
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target,
                                 flatten=True)["sessionId"]

    def call(self, method: str, session: bool = False, **params):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        while True:
            reply = json.loads(self.ws.recv(timeout=120))
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def page(self, method: str, **params):
        return self.call(method, session=True, **params)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.page("Page.captureScreenshot", format="png")["data"])


def start_chromium(profile: Path, width: int, height: int) -> tuple[subprocess.Popen, str]:
    """Headless Chromium with DevTools on a free loopback port; (process, browser ws URL)."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which(
        "google-chrome")
    if exe is None:
        sys.exit("take.py: chromium not found (apt-get install -y chromium)")
    proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                             "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
                             f"--window-size={width},{height}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = profile / "DevToolsActivePort"
    for _ in range(300):
        if port_file.is_file() and len(port_file.read_text().split()) >= 2:
            port, path = port_file.read_text().split()[:2]
            return proc, f"ws://127.0.0.1:{port}{path}"
        time.sleep(0.1)
    proc.kill()
    sys.exit("take.py: chromium did not start its DevTools endpoint")


def wait_listening(port: int, timeout: float = 60.0) -> None:
    """Block until something accepts TCP connections on 127.0.0.1:port."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    sys.exit(f"take.py: nothing listens on 127.0.0.1:{port} after {timeout:g} s")


def click(tools: DevTools, x: float, y: float, count: int = 1) -> None:
    for kind in ("mousePressed", "mouseReleased"):
        tools.page("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                   clickCount=count)


def key(tools: DevTools, name: str, code: str, vk: int, modifiers: int = 0) -> None:
    for kind in ("keyDown", "keyUp"):
        tools.page("Input.dispatchKeyEvent", type=kind, key=name, code=code,
                   windowsVirtualKeyCode=vk, modifiers=modifiers)


def set_time(tools: DevTools, seconds: float, field: tuple[float, float]) -> None:
    """Type ``seconds`` into the time panel's time field (at ``field``, window pixels)."""
    click(tools, *field)
    time.sleep(0.5)
    key(tools, "a", "KeyA", 65, modifiers=2)  # Ctrl+A: select the field's text
    tools.page("Input.insertText", text=f"{seconds:g}s")
    key(tools, "Enter", "Enter", 13)


def shows_recording(png: bytes) -> bool:
    """Whether the page shows the recording: the domain view's density image (viridis, dark
    purple to yellow) covers a good part of the window, which rerun's welcome page and an
    empty layout do not."""
    img = Image.open(io.BytesIO(png)).convert("RGB").reduce(4)
    r, g, b = (np.asarray(c, dtype=int) for c in img.split())
    viridis_low = (r < 90) & (g < 60) & (b > 60) & (b < 140)  # the colormap's dark end
    return float(viridis_low.mean()) > 0.02


def settle(tools: DevTools, *, every: float, timeout: float) -> bytes:
    """The page's screenshot once it shows the recording and two consecutive screenshots
    ``every`` seconds apart are identical (the viewer has loaded and drawn everything)."""
    deadline = time.monotonic() + timeout
    last = b""
    while time.monotonic() < deadline:
        time.sleep(every)
        shot = tools.screenshot()
        if shot == last and shows_recording(shot):
            return shot
        last = shot
    sys.exit(f"take.py: the viewer did not show the recording within {timeout:g} s")


def small_png(data: bytes, path: Path) -> int:
    """Write ``data`` as a 256-colour PNG at ``path``; its size in bytes."""
    img = Image.open(io.BytesIO(data)).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path.stat().st_size


def default_times(rrd: Path) -> list[float]:
    """The start, the moment the robots have done half of their mean motion (mid-transient),
    and the end of the animation."""
    ent = read_recording(rrd).entities["/domain/rollouts/robots"]
    P = np.stack([np.asarray(p, dtype=float) for p in ent.components["Points2D:positions"]])
    motion = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=2).mean(axis=1))]
    mid = int(np.searchsorted(motion, 0.5 * motion[-1])) if motion[-1] > 0 else 1
    return [round(ent.times[i], 1) for i in (0, mid, -1)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run folder (or .rrd)")
    ap.add_argument("--out", default="docs/screenshots", help="folder of the PNGs")
    ap.add_argument("--times", default=None,
                    help="comma-separated sim times in s (default: start, early, end)")
    ap.add_argument("--width", type=int, default=1500)
    ap.add_argument("--height", type=int, default=860)
    ap.add_argument("--time-field", default="391,725",
                    help="window pixel x,y of the time panel's time field (default: where "
                         "rerun 0.41 draws it in a 1500 x 860 window)")
    ap.add_argument("--every", type=float, default=5.0,
                    help="seconds between the screenshots compared (default 5)")
    ap.add_argument("--timeout", type=float, default=300.0,
                    help="seconds to wait for the viewer per screenshot (default 300)")
    args = ap.parse_args(argv)
    os.environ.setdefault("CI", "1")  # rerun: no analytics
    rrd = find_recording(args.run)
    field = tuple(float(v) for v in args.time_field.split(","))
    times = ([float(t) for t in args.times.split(",")] if args.times else default_times(rrd))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan_viewer(rrd, web=True)
    # its own process group: the ``rerun`` script execs a binary that must stop with it
    server = subprocess.Popen(plan.command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=dict(os.environ, CI="1"), start_new_session=True)
    with tempfile.TemporaryDirectory(prefix="densnav-shots-") as profile:
        browser, ws_url = start_chromium(Path(profile), args.width, args.height)
        try:
            wait_listening(plan.data_port)
            wait_listening(plan.web_port)
            tools = DevTools(ws_url)
            tools.page("Emulation.setDeviceMetricsOverride", width=args.width,
                       height=args.height, deviceScaleFactor=1, mobile=False)
            tools.page("Page.navigate", url=plan.url)
            settle(tools, every=args.every, timeout=args.timeout)
            for t in times:
                set_time(tools, t, field)
                shot = settle(tools, every=args.every, timeout=args.timeout)
                path = out / f"viewer-t{t:g}s.png"
                size = small_png(shot, path)
                print(f"{path}  t = {t:g} s  {size / 1024:.0f} KB")
        finally:
            browser.terminate()
            os.killpg(server.pid, signal.SIGTERM)
            browser.wait(timeout=30)
            server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
