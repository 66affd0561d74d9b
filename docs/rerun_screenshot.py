"""Regenerate docs/rerun-layout.png: the default Rerun layout of a recorded run, from a real viewer.

Records SCENARIO in process (`dcuav.gcu.sim.run_scenario` feeding
`dcuav.common.recording.recorder.Recorder`), serves the recording with Rerun's web viewer on
loopback only (``rerun --serve-web --bind 127.0.0.1``) and photographs it with headless Chromium
driven over the DevTools protocol on a pipe (no network port, standard library only). Needs a
``chromium`` binary (Debian: ``apt-get install chromium``); WebGL comes from SwiftShader, so no GPU
is needed.

The viewer opens a finished recording at its end, where the UAV sits on its goal and the
flown path hides the plan; the picture is taken mid-flight (`--at`, simulated seconds): a
click on the collapsed time panel's scrubber moves the time cursor there (the blueprint has
no field for the cursor, and the web viewer ignores a ``#when=`` fragment on a proxy URL).
The click's place is computed from the viewer's layout; the viewer may play on from there
until the picture is taken, a few seconds later (with the software rasterizer, a fraction
of a simulated second): check the time at the bottom right of the picture.

    .venv/bin/python docs/rerun_screenshot.py [--scenario case2] [--at 20] [--out FILE.png]
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Sequence
from pathlib import Path

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-background-networking", "--disable-component-update", "--no-first-run",
    "--disable-sync", "--remote-debugging-pipe",
)  # fmt: skip


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def record(scenario: str, path: Path) -> float:
    """Record `scenario` in process into `path`; the simulated time the run ended at."""
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.logger import run_recording
    from dcuav.gcu.sim import run_scenario

    sc = Scenario.load(scenario)
    with run_recording(sc, path) as recorder:
        result = run_scenario(sc, observer=recorder.record)
        recorder.log_summary(result.summary)
    return float(result.summary["sim_time_s"])


# The scrubber of the collapsed time panel, in CSS pixels of the page: it starts after the
# play controls and the timeline's name and ends before the current time's field, spanning
# the recording's whole time range (measured on rerun 0.41's web viewer).
SCRUBBER_LEFT_PX = 294
SCRUBBER_RIGHT_MARGIN_PX = 211
TIME_PANEL_FROM_BOTTOM_PX = 15


def scrubber_point(t_s: float, t_end_s: float, width: int, height: int) -> tuple[float, float]:
    """Where on the page a click puts the time cursor at `t_s` of a run ending at `t_end_s`."""
    span = width - SCRUBBER_RIGHT_MARGIN_PX - SCRUBBER_LEFT_PX
    frac = min(max(t_s / t_end_s, 0.0), 1.0) if t_end_s > 0 else 1.0
    return SCRUBBER_LEFT_PX + frac * span, height - TIME_PANEL_FROM_BOTTOM_PX


class DevTools:
    """Chromium's DevTools protocol over --remote-debugging-pipe (fd 3 in, fd 4 out)."""

    def __init__(self, chromium: str, width: int, height: int, log: Path) -> None:
        to_child, self._out = os.pipe()
        self._in, from_child = os.pipe()

        def fds() -> None:  # in the child: its fds 3 and 4, inheritable
            a, b = os.dup(to_child), os.dup(from_child)
            os.dup2(a, 3)
            os.dup2(b, 4)
            os.set_inheritable(3, True)
            os.set_inheritable(4, True)

        with open(log, "w") as err:
            self.proc = subprocess.Popen(
                [chromium, *CHROMIUM_FLAGS, f"--window-size={width},{height}", "about:blank"],
                preexec_fn=fds, close_fds=False, stdout=err, stderr=err,
            )  # fmt: skip
        os.close(to_child)
        os.close(from_child)
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._out, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]
            chunk = os.read(self._in, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk

    def close(self) -> None:
        with contextlib.suppress(RuntimeError, OSError):
            self.call("Browser.close")
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._in)
        os.close(self._out)


def screenshot(
    url: str,
    out: Path,
    *,
    width: int,
    height: int,
    wait_s: float,
    log: Path,
    clicks: Sequence[tuple[float, float]] = (),
) -> None:
    """Load `url`, wait `wait_s`, click at each of `clicks` (CSS pixels), photograph."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("no chromium binary (apt-get install chromium)")
    dt = DevTools(chromium, width, height, log)
    try:
        target = dt.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = dt.call("Target.attachToTarget", {"targetId": target, "flatten": True})
        sid = session["sessionId"]
        dt.call("Page.enable", session=sid)
        metrics = {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}
        dt.call("Emulation.setDeviceMetricsOverride", metrics, session=sid)
        dt.call("Page.navigate", {"url": url}, session=sid)
        time.sleep(wait_s)  # the viewer (wasm) loads, streams the file in and renders
        for x, y in clicks:
            for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
                event = {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1}
                dt.call("Input.dispatchMouseEvent", event, session=sid)
            time.sleep(min(3.0, wait_s / 4))  # the software rasterizer draws what changed
        data = dt.call("Page.captureScreenshot", {"format": "png"}, session=sid)["data"]
        out.write_bytes(base64.b64decode(data))
    finally:
        dt.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="case2")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("rerun-layout.png"))
    parser.add_argument("--size", default="1600x1000", help="WIDTHxHEIGHT in pixels")
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to let it render")
    parser.add_argument(
        "--at", type=float, default=20.0, help="simulated seconds to show (negative: the end)"
    )
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    from dcuav.common.runtime.logger import _rerun_cli, _wait_listening

    with tempfile.TemporaryDirectory(prefix="dcuav-shot-") as tmp:
        rrd = Path(tmp) / "recording.rrd"
        t_end = record(args.scenario, rrd)
        grpc, web = free_port(), free_port()
        server_log = open(Path(tmp) / "rerun.log", "w+b")  # noqa: SIM115 - closed below
        server = subprocess.Popen(
            [*_rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
             "--web-viewer-port", str(web), str(rrd)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=server_log,
        )  # fmt: skip
        try:
            _wait_listening(web, 30.0, server, server_log)
            proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            url = f"http://127.0.0.1:{web}/?url={proxy}"
            # Twice: a viewer still taking the file in follows its end and moves away again.
            clicks = [] if args.at < 0 else [scrubber_point(args.at, t_end, width, height)] * 2
            screenshot(url, args.out, width=width, height=height, wait_s=args.wait,
                       log=Path(tmp) / "chromium.log", clicks=clicks)  # fmt: skip
        finally:
            server.terminate()
            server.wait(10)
            server_log.close()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
