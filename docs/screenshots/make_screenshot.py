"""Redo docs/screenshots/viewer.png: the Rerun viewer, with the recording's own blueprint, on a real walk.

    .venv/bin/python docs/screenshots/make_screenshot.py [--recording DIR] [--steps 2] [--out PNG]

Without --recording it first records `amber-hil sim --steps N` into a temporary folder. It then
serves the recording with Rerun's web viewer on 127.0.0.1, opens it in headless Chromium (software
WebGL: `apt-get install chromium`), waits until the viewer has drawn, and captures the page through
the DevTools protocol (`websocket-client` from PyPI). `chromium --screenshot` alone fires before
the viewer's wasm app has drawn anything. The segments are merged into one compacted file first
(`rerun rrd optimize`). Every process it starts is stopped by its pid.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = Path(__file__).resolve().parent / "viewer.png"
WINDOW = (1600, 1000)
LOADED_PNG_BYTES = 100_000
# A static file server on loopback that lets the viewer page (another port: another origin) fetch the file.
_FILE_SERVER = """
import functools, http.server, sys
class Handler(http.server.SimpleHTTPRequestHandler):
    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()
handler = functools.partial(Handler, directory=sys.argv[2])
http.server.ThreadingHTTPServer(("127.0.0.1", int(sys.argv[1])), handler).serve_forever()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def _record(steps: int, folder: Path) -> None:
    cli = Path(sys.executable).with_name("amber-hil")
    env = dict(os.environ, RERUN_ANALYTICS="0")
    subprocess.run(
        [str(cli), "sim", "--steps", str(steps), "--rrd", str(folder)], check=True, env=env, stdout=subprocess.DEVNULL
    )


def _capture(devtools_port: int, out: Path) -> None:
    import websocket  # websocket-client

    pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{devtools_port}/json", timeout=10))
    page = next(p for p in pages if p.get("type") == "page")
    ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=300)

    def call(n: int, method: str, params: dict) -> dict:
        ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            reply = json.loads(ws.recv())
            if reply.get("id") == n:
                return reply

    try:
        reply = call(1, "Page.captureScreenshot", {"format": "png"})
    finally:
        ws.close()
    out.write_bytes(base64.b64decode(reply["result"]["data"]))


def _wait_until_drawn(devtools_port: int, out: Path, max_wait_s: float) -> None:
    """Capture every 20 s until the picture has content and has stopped changing size (the wasm viewer
    on software GL loads a recording in minutes, not seconds, on a busy machine)."""
    deadline = time.monotonic() + max_wait_s
    previous = 0
    while True:
        time.sleep(20)
        _capture(devtools_port, out)
        size = out.stat().st_size
        # A loading page is a small, mostly white PNG (≈ 25 KB here); the drawn layout is several times that.
        if size > LOADED_PNG_BYTES and abs(size - previous) < 0.02 * size:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"the viewer had not drawn the recording after {max_wait_s:g} s (last capture in {out})")
        previous = size


def _start(cmd: list[str], **kwargs) -> subprocess.Popen:
    """A process in its own group: `rerun` is a launcher of the viewer binary, chromium a tree of processes."""
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, **kwargs)


def _stop(proc: subprocess.Popen) -> None:
    """Stop the process group this script started (its id is the started process's pid)."""
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recording", type=Path, default=None, help="a recording folder (default: record a new walk)")
    p.add_argument("--steps", type=int, default=2, help="steps of the walk recorded when no --recording is given")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"PNG to write (default {DEFAULT_OUT})")
    p.add_argument(
        "--wait",
        type=float,
        default=1200.0,
        help="at most this many seconds for the viewer to load and draw (default 1200)",
    )
    args = p.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        print("make_screenshot: no chromium on PATH (apt-get install chromium)", file=sys.stderr)
        return 2
    sys.path.insert(0, str(REPO))
    from amber_hil.telemetry.rrd import recording_files, rerun_cli

    with tempfile.TemporaryDirectory(prefix="amber-screenshot-") as tmp:
        folder = args.recording
        if folder is None:
            folder = Path(tmp) / "walk"
            _record(args.steps, folder)
        files = [str(f) for f in recording_files(folder)]
        # One compacted file: the web viewer on software GL ingests a few large chunks far faster than
        # the thousands of small ones of a segmented recording.
        merged = Path(tmp) / "merged.rrd"
        subprocess.run(
            [rerun_cli(), "rrd", "optimize", *files, "-o", str(merged)],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=dict(os.environ, RERUN_ANALYTICS="0"),
        )
        web, grpc, files_port, devtools = _free_port(), _free_port(), _free_port(), _free_port()
        env = dict(os.environ, RERUN_ANALYTICS="0")
        # The viewer page from Rerun's own web server; the recording over plain HTTP, fetched whole.
        server = _start(
            [rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc)],
            env=env,
        )
        http = _start([sys.executable, "-c", _FILE_SERVER, str(files_port), tmp])
        browser = None
        try:
            _wait_port(web, 60)
            _wait_port(files_port, 60)
            recording_url = f"http://127.0.0.1:{files_port}/merged.rrd"
            url = f"http://127.0.0.1:{web}?url=" + urllib.parse.quote(recording_url, safe="")
            browser = _start(
                [
                    chromium,
                    "--headless=new",
                    "--no-sandbox",
                    "--use-angle=swiftshader",
                    "--enable-unsafe-swiftshader",
                    "--ignore-gpu-blocklist",
                    f"--window-size={WINDOW[0]},{WINDOW[1]}",
                    # Headless pages are throttled like background tabs: the viewer ingests data in its frame
                    # loop, so without these it loads a few chunks a second.
                    "--disable-background-timer-throttling",
                    "--disable-renderer-backgrounding",
                    "--disable-backgrounding-occluded-windows",
                    f"--remote-debugging-port={devtools}",
                    "--remote-allow-origins=*",
                    f"--user-data-dir={Path(tmp) / 'chromium'}",
                    url,
                ]
            )
            _wait_port(devtools, 60)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            _wait_until_drawn(devtools, args.out, args.wait)
        finally:
            if browser is not None:
                _stop(browser)
            _stop(http)
            _stop(server)
    print(f"wrote {args.out} ({len(files)} segment(s) of {folder})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
