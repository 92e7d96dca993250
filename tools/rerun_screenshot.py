"""A screenshot of a recording in the rerun web viewer, taken by a real headless browser.

    python3 tools/rerun_screenshot.py runs/kin/recording.rrd docs/rerun_viewer.png

What it does, all on localhost: ``rerun --serve-web`` serves the web viewer (the same viewer
``rerun recording.rrd`` opens natively, compiled to WebAssembly), a small HTTP server here serves the
.rrd file itself (the viewer downloads it whole: much faster than streaming it through rerun's gRPC
proxy, which under a software renderer lags by minutes); headless Chromium
(Debian's ``chromium``, software rendering through SwiftShader) opens the viewer page, waits until
the recording has loaded and drawn, and saves a screenshot through the DevTools protocol
(``Page.captureScreenshot``, driven with the ``websockets`` package). The browser runs with a
throw-away profile and without background networking, component updates or first-run pages.

Why a browser rather than the native viewer: the native viewer needs a display and a GPU; the web
viewer renders in a headless browser on a CPU, so the picture in the README is of the real viewer
opening the real recording with its default blueprint.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import functools
import http.server
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path


class _CorsHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with the CORS header the viewer (on another port) needs to fetch them."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):  # quiet
        pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                return response.read().decode()
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{url} did not answer within {timeout:.0f} s") from None
            time.sleep(0.3)


async def _capture(devtools: str, url: str, out: Path, *, width: int, height: int, settle: float) -> None:
    import websockets

    async with websockets.connect(devtools, max_size=64 * 2**20) as ws:
        ids = iter(range(1, 10**6))

        async def call(method: str, **params):
            message_id = next(ids)
            await ws.send(json.dumps({"id": message_id, "method": method, "params": params}))
            while True:
                reply = json.loads(await ws.recv())
                if reply.get("id") == message_id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        await call("Page.enable")
        await call("Page.navigate", url=url)
        await asyncio.sleep(settle)  # WebAssembly start-up, the recording's download, the first frames
        shot = await call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["data"]))


def screenshot(recording: Path, out: Path, *, width: int = 1600, height: int = 900, settle: float = 240.0,
               browser: str | None = None) -> Path:
    browser = browser or shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser:
        raise SystemExit("no chromium found (Debian: apt-get install -y chromium)")
    recording = Path(recording).resolve()
    web_port, grpc_port, debug_port = _free_port(), _free_port(), _free_port()
    files = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(_CorsHandler, directory=str(recording.parent)))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    viewer = subprocess.Popen(["rerun", "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                               "--port", str(grpc_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    profile = tempfile.mkdtemp(prefix="mjtestbed-chromium-")
    chrome = None
    try:
        _wait_http(f"http://127.0.0.1:{web_port}/", 60)
        chrome = subprocess.Popen([browser, "--headless", "--no-sandbox", "--disable-gpu",
                                   "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                                   "--disable-background-networking", "--disable-component-update", "--no-first-run",
                                   f"--user-data-dir={profile}", f"--remote-debugging-port={debug_port}",
                                   "--remote-allow-origins=*", f"--window-size={width},{height}", "about:blank"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        pages = json.loads(_wait_http(f"http://127.0.0.1:{debug_port}/json", 30))
        devtools = next(p["webSocketDebuggerUrl"] for p in pages if p.get("type") == "page")
        rrd = f"http://127.0.0.1:{files.server_address[1]}/{urllib.parse.quote(recording.name)}"
        url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(rrd, safe='')}"
        asyncio.run(_capture(devtools, url, out, width=width, height=height, settle=settle))
    finally:
        for process in (chrome, viewer):
            if process is not None:
                process.terminate()
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()
        files.shutdown()
        shutil.rmtree(profile, ignore_errors=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--settle", type=float, default=240.0,
                        help="seconds to let the viewer load and draw (software rendering loads ~1 s of a paper run a second)")
    args = parser.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(screenshot(args.recording, args.out, width=args.width, height=args.height, settle=args.settle))
    return 0


if __name__ == "__main__":
    sys.exit(main())
