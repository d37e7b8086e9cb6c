"""The real native viewer renders a short recording: not blank, and the gripper view shows the
estimate (its orange outline). Rendered on the CPU (Mesa lavapipe, `mesa-vulkan-drivers`,
installed by .ci/run) with ``rerun --headless --screenshot-to``."""

from __future__ import annotations

import ctypes.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from test_rerun_offline import CONFIG, feed, make_run

from psn_daemon.config.loader import load_config
from psn_daemon.view.offline import OfflineView
from psn_daemon.viz import style

W, H = 1600, 900


def _viewer() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if found is None:
        pytest.skip("the rerun binary is not installed")
    icds = list(Path("/usr/share/vulkan/icd.d").glob("*.json"))
    if ctypes.util.find_library("vulkan") is None or not icds:
        pytest.skip("no Vulkan driver for headless rendering (apt-get install mesa-vulkan-drivers)")
    return found


def _png(path: Path) -> np.ndarray:
    """The screenshot as (h, w, 3) uint8 (Pillow comes with matplotlib)."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


@pytest.mark.slow
def test_native_viewer_shows_the_estimate(tmp_path: Path) -> None:
    exe = _viewer()
    rr.set_strict_mode(True)
    cfg = load_config(CONFIG)
    path = tmp_path / "short.rrd"
    sink = OfflineView(path, cfg)
    feed(sink, make_run(cfg, 1500))
    sink.close()
    shot = tmp_path / "shot.png"
    env = {**os.environ, "RUST_LOG": "error", "XDG_RUNTIME_DIR": str(tmp_path)}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    last = ""
    for _attempt in range(2):
        # Streamed on stdin: a file path goes through the viewer's catalog, which in 0.41
        # sometimes shoots before the recording has loaded ("Data source finished without
        # loading a recording"); a stream is shown at its end, the same image every time.
        with path.open("rb") as f:
            r = subprocess.run([exe, "-", "--headless", "--window-size", f"{W}x{H}",
                                "--screenshot-to", str(shot)], stdin=f, env=env, capture_output=True,
                               text=True, timeout=120, cwd=tmp_path)
        last = r.stderr[-2000:]
        if r.returncode != 0 and ("render context" in r.stderr or "adapter" in r.stderr.lower()):
            pytest.skip(f"the viewer cannot render here: {last}")
        assert r.returncode == 0, last
        img = _png(shot)
        gripper = img[: int(img.shape[0] * 0.75), : int(img.shape[1] * 0.38)]  # left column
        orange = np.all(np.abs(gripper.astype(int) - style.EST_RGB) <= 30, axis=-1)
        if orange.sum() > 2000:
            break
    assert img.std() > 10, "the screenshot is blank"
    assert img.shape[1] >= W, img.shape
    # The estimate's outline is drawn in the gripper view (and the sensors' blue around it).
    assert orange.sum() > 2000, f"no estimate in the gripper view ({orange.sum()} orange pixels)"
    blue = np.all(np.abs(gripper.astype(int) - style.SENSOR_RGB) <= 40, axis=-1)
    assert blue.sum() > 200, "no sensors / lines of sight in the gripper view"
