#!/usr/bin/env python3
"""Check that ``psn-daemon run --web-viewer PORT`` works for a user with only a browser.

Runs the daemon on a simulated scenario with ``--rerun-serve --web-viewer``, opens the printed
web-viewer URL in headless Chromium through Playwright (Debian's ``chromium``, WebGL2 through
ANGLE/SwiftShader; no browser download), waits for the viewer to start ("App started." on the
console), lets it render until two screenshots in a row are identical, and saves the last one.

Fails (exit 1) when the page or the viewer crashes, the viewer never starts, or the picture shows
no data: the estimate's orange must be on screen (the gripper view and the state plots use it).

Needs: ``apt-get install chromium fonts-liberation`` and ``pip install playwright`` (in the venv).
A tool, not a CI test. Usage::

    tools/browser_check.py                       # -> /tmp/psn-web-viewer.png
    tools/browser_check.py --out web.png --wait 60
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.viz import style  # noqa: E402
from psn_daemon.viz import viewer as viewer_mod  # noqa: E402

log = logging.getLogger("browser_check")

CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _orange_pixels(png: bytes) -> int:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int(np.all(np.abs(img - style.EST_RGB) <= 30, axis=-1).sum())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "psn4.yaml")
    ap.add_argument("--scenario", type=Path,
                    default=ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "psn-web-viewer.png")
    ap.add_argument("--wait", type=float, default=90.0, help="max seconds for the page to settle")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        from playwright.sync_api import TimeoutError as PlaywrightTimeout
        from playwright.sync_api import sync_playwright
    except ImportError:
        log.error("needs playwright: .venv/bin/pip install playwright (no browser download needed)")
        return 2

    grpc_port, web_port = _free_port(), _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="psn-web-"))
    cmd = [str(Path(sys.executable).parent / "psn-daemon"), "run", "--config", str(a.config),
           "--sim", str(a.scenario), "--sim-keep-running", "--rerun-serve", str(grpc_port),
           "--web-viewer", str(web_port), "--no-stream",
           "--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", "--status-socket", "none",
           "--status-line", "off"]
    log.info("daemon: %s", " ".join(cmd))
    env = {**os.environ, "TMPDIR": str(tmp)}
    daemon = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=env)
    failures: list[str] = []
    try:
        # Read the daemon's stderr all along (a full pipe would stall it); it prints the URL.
        lines: list[str] = []
        got_url = threading.Event()

        def drain() -> None:
            assert daemon.stderr is not None
            for line in daemon.stderr:
                lines.append(line.rstrip())
                if "web viewer at http" in line:
                    got_url.set()

        threading.Thread(target=drain, daemon=True).start()
        got_url.wait(60)
        url = next((m.group(1) for ln in lines if (m := re.search(r"web viewer at (http://\S+)", ln))),
                   None)
        if url is None:
            log.error("the daemon never printed a web viewer URL:\n%s", "\n".join(lines[-20:]))
            return 1
        log.info("opening %s", url)
        time.sleep(3.0)             # some history to show
        console: list[str] = []
        crashed: list[str] = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=a.chromium, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 900}, color_scheme="dark")
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.on("pageerror", lambda e: crashed.append(f"page error: {e}"))
            page.on("crash", lambda: crashed.append("the page crashed"))
            page.goto(url, wait_until="load", timeout=60_000)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 60 and not any("App started" in c for c in console):
                page.wait_for_timeout(500)
            started = any("App started" in c for c in console)
            log.info("viewer %s after %.1f s", "started" if started else "did NOT start",
                     time.monotonic() - t0)
            prev, png, shots = b"", b"", 0
            while time.monotonic() - t0 < a.wait and not crashed:
                page.wait_for_timeout(3000)
                try:   # a software-rendered frame on a busy machine can take a while
                    png = page.screenshot(timeout=120_000)
                except PlaywrightTimeout:
                    log.info("screenshot timed out; retrying")
                    continue
                shots += 1
                if png == prev and _orange_pixels(png) >= 2000:
                    break
                prev = png
            a.out.write_bytes(png)
            browser.close()
        a.out.with_suffix(".console.txt").write_text("\n".join(console))
        panics = [c for c in console if "panic" in c.lower() or "crash" in c.lower()]
        orange = _orange_pixels(png) if png else 0
        log.info("saved %s after %d shots; %d orange (estimate) pixels; %d console messages",
                 a.out, shots, orange, len(console))
        if not started:
            failures.append("the viewer never logged 'App started.'")
        failures += crashed + [f"console: {c}" for c in panics]
        if orange < 2000:
            failures.append(f"no data on screen ({orange} pixels of the estimate's colour)")
    finally:
        viewer_mod.stop_process(daemon, timeout_s=20, sig=signal.SIGTERM)
        shutil.rmtree(tmp, ignore_errors=True)
    for f in failures:
        log.error("FAIL: %s", f)
    if not failures:
        log.info("OK: the web viewer shows the daemon's live data")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
