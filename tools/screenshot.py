#!/usr/bin/env python3
"""Screenshot of the live rerun view: what a user sees while the daemon runs.

Runs ``psn-daemon run --sim SCENARIO --rerun-serve PORT`` (the simulated board, so the true
cylinder is drawn too; the daemon's child ``psn-daemon view`` serves the view), starts a
headless native viewer (``rerun.experimental.ViewerClient``,
rendered on the CPU through Mesa's lavapipe Vulkan driver), points it at the daemon's gRPC server
like any late viewer, pauses it at a fixed board time and saves the PNG once the plots have
stopped moving (two identical frames in a row).

Needs Debian's ``mesa-vulkan-drivers``. Usage::

    tools/screenshot.py                                  # -> docs/img/psn-viewer.png
    tools/screenshot.py --at 9.5 --out /tmp/view.png --scenario config/scenarios/path_example.yaml
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psn_daemon.viz import viewer as viewer_mod  # noqa: E402

log = logging.getLogger("screenshot")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def _stable_screenshot(viewer: object, out: Path, timeout_s: float) -> int:
    """Take screenshots until two in a row are identical (plots settle slowly on a CPU
    renderer); save the last one. Returns the number of shots taken."""
    prev = b""
    n = 0
    end = time.monotonic() + timeout_s
    while True:
        png = viewer.take_screenshot()  # type: ignore[attr-defined]
        n += 1
        if png == prev or time.monotonic() > end:
            break
        prev = png
        time.sleep(1.5)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "psn4.yaml")
    ap.add_argument("--scenario", type=Path,
                    default=ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml")
    ap.add_argument("--at", type=float, default=13.0,
                    help="board time to pause at, s (past the filter's start-up transient)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "psn-viewer.png")
    ap.add_argument("--settle", type=float, default=45.0, help="max seconds to wait for stable plots")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    from rerun.experimental import ViewerClient

    exe = Path(sys.executable).parent / "psn-daemon"
    grpc_port, viewer_port = _free_port(), _free_port()
    url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    cmd = [str(exe), "run", "--config", str(a.config), "--sim", str(a.scenario),
           "--rerun-serve", str(grpc_port), "--no-stream",
           "--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", "--status-socket", "none",
           "--status-line", "off", "--sim-keep-running"]
    log.info("daemon: %s", " ".join(cmd))
    tmp = Path(tempfile.mkdtemp(prefix="psn-shot-"))
    env = {**os.environ, "RUST_LOG": "error", "TMPDIR": str(tmp)}
    daemon = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env)
    viewer = None
    try:
        _wait_port(grpc_port, 30.0)
        # Let the board run past the pause time, so the view has history on both sides.
        time.sleep(a.at + 2.0)
        if daemon.poll() is not None:
            raise RuntimeError(f"the daemon exited with code {daemon.returncode}")
        os.environ["RUST_LOG"] = "error"     # no notification pop-ups over the views
        os.environ["TMPDIR"] = str(tmp)
        viewer = ViewerClient.spawn(headless=True, port=viewer_port, hide_welcome_screen=True,
                                    executable_path=str(Path(sys.executable).parent / "rerun"))
        viewer.open(url)
        # The history streams in first (longer on a loaded CPU): until its timeline has
        # arrived the viewer refuses the time.
        end = time.monotonic() + 60.0
        while True:
            time.sleep(2.0)
            try:
                viewer.set_time("board_time", duration=a.at, play_state="paused")
                break
            except ConnectionError as exc:
                if "no timelines" not in str(exc) or time.monotonic() > end:
                    raise
        n = _stable_screenshot(viewer, a.out, a.settle)
        log.info("wrote %s (%d shots until stable; paused at board time %.2f s)", a.out, n, a.at)
    finally:
        if viewer is not None:
            with contextlib.suppress(Exception):
                viewer.quit(timeout=5.0)
        viewer_mod.stop_process(daemon, timeout_s=15, sig=signal.SIGTERM)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
