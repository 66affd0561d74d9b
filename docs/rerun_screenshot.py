"""Regenerate docs/rerun-layout.png: the default Rerun layout of a recorded run, from a real viewer.

Records SCENARIO in process (`dcuav.gcu.sim.run_scenario` feeding
`dcuav.common.recording.recorder.Recorder`), serves
the recording with Rerun's web viewer on loopback only (``rerun --serve-web --bind 127.0.0.1``)
and photographs it with headless Chromium driven over the DevTools protocol on a pipe (no
network port, standard library only). Needs a ``chromium`` binary (Debian: ``apt-get install
chromium``); WebGL comes from SwiftShader, so no GPU is needed.

    .venv/bin/python docs/rerun_screenshot.py [--scenario case2] [--out docs/rerun-layout.png]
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


def record(scenario: str, path: Path) -> None:
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.runtime.logger import run_recording
    from dcuav.gcu.sim import run_scenario

    sc = Scenario.load(scenario)
    with run_recording(sc, path) as recorder:
        result = run_scenario(sc, observer=recorder.record)
        recorder.log_summary(result.summary)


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


def screenshot(url: str, out: Path, *, width: int, height: int, wait_s: float, log: Path) -> None:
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
        data = dt.call("Page.captureScreenshot", {"format": "png"}, session=sid)["data"]
        out.write_bytes(base64.b64decode(data))
    finally:
        dt.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="case2")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("rerun-layout.png"))
    parser.add_argument("--size", default="1600x1000", help="WIDTHxHEIGHT in pixels")
    parser.add_argument("--wait", type=float, default=40.0, help="seconds to let it render")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    from dcuav.common.runtime.logger import _rerun_cli, _wait_listening

    with tempfile.TemporaryDirectory(prefix="dcuav-shot-") as tmp:
        rrd = Path(tmp) / "recording.rrd"
        record(args.scenario, rrd)
        grpc, web = free_port(), free_port()
        server = subprocess.Popen(
            [*_rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
             "--web-viewer-port", str(web), str(rrd)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            _wait_listening(web, 30.0, server)
            proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            url = f"http://127.0.0.1:{web}/?url={proxy}"
            screenshot(url, args.out, width=width, height=height, wait_s=args.wait,
                       log=Path(tmp) / "chromium.log")  # fmt: skip
        finally:
            server.terminate()
            server.wait(10)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
