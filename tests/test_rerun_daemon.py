"""``psn-daemon run --rrd`` on the simulated board (the daemon publishes on Zenoh, its child
``psn-daemon view`` writes the .rrd): every estimate of the controller stream is in the .rrd
with the same values and board time, truth too; SIGTERM and SIGKILL still leave a readable
file; replay and experiments write the same view offline."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from psn_daemon.client import EstimateClient
from psn_daemon.config.loader import load_config
from psn_daemon.config.types import STATE_NAMES
from psn_daemon.view.offline import device_name
from psn_daemon.viz import style
from psn_daemon.viz.rrd_read import n_blueprints, read_rrd

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "psn4.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper_4_3_sinusoid.yaml"
EXE = str(Path(sys.executable).parent / "psn-daemon")
DEVICE = "rerun-test"
#: the entity subtree of DEVICE
PRE = style.device_prefix(DEVICE)
#: the offline commands' subtree (the config's device: this host's name)
OFF = style.device_prefix(device_name(load_config(CONFIG)))


def _zenoh() -> list[str]:
    """A Zenoh endpoint of its own for each daemon (tests run in parallel)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return ["--zenoh-listen", f"tcp/127.0.0.1:{port}", "--zenoh-device", DEVICE]


def _config(tmp: Path, port: int) -> Path:
    p = tmp / "psn.yaml"
    p.write_text(CONFIG.read_text() + f"\nstream:\n  destinations: [127.0.0.1:{port}]\n")
    return p


def _daemon(args: list[str], **kw) -> subprocess.Popen[str]:
    return subprocess.Popen([EXE, "run", "--status-socket", "none", "--status-line", "off", *_zenoh(),
                             *args],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_rows(path: Path, entity: str, n: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size > 0:
            try:
                if len(read_rrd(path).get(entity, {}).get("t", [])) >= n:
                    return
            except Exception:
                pass            # a chunk half written: read again
        time.sleep(0.3)
    raise AssertionError(f"{path} never got {n} rows of {entity}")


@pytest.mark.slow
def test_stream_estimates_are_all_in_the_rrd_and_replay_writes_the_same(tmp_path: Path) -> None:
    client = EstimateClient(port=0)
    got = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            got.extend(client.iter(timeout_s=0.2))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    rrd = tmp_path / "live.rrd"
    d = _daemon(["--config", str(_config(tmp_path, client.port)), "--sim", str(SCENARIO),
                 "--duration", "3", "--rrd", str(rrd), "--record", str(tmp_path / "rec") + "/"])
    _, err = d.communicate(timeout=60)
    stop.set()
    th.join(5)
    assert d.returncode == 0, err[-3000:]
    assert f"rerun: recording to {rrd}" in err                   # announced at start-up
    assert len(got) > 1000
    data = read_rrd(rrd)
    q = data[PRE + style.state_path("q1")]
    t_rrd = q["t"]
    by_t = {int(t): i for i, t in enumerate(t_rrd)}
    X = {n: np.array(data[PRE + style.state_path(n)]["Scalars:scalars"])[:, 0] for n in STATE_NAMES}
    missing = [e.seq for e in got if e.t_board_us * 1000 not in by_t]
    assert not missing, f"{len(missing)} streamed estimates are not in the .rrd (first {missing[:5]})"
    for e in got:
        i = by_t[e.t_board_us * 1000]
        for j, n in enumerate(STATE_NAMES):
            # the same float64, bit for bit (NaN where no object is tracked)
            assert X[n][i].tobytes() == e.x[j].tobytes(), (n, e.seq)
    assert len(t_rrd) == len(got)                                  # and nothing else
    assert len(data[PRE + style.truth_path("q2")]["t"]) > 400           # SIM_TRUTH made it too (200 Hz)
    assert len(data[PRE + style.TRUTH]["t"]) > 30
    texts = [r[0] for r in data[PRE + style.EVENTS]["TextLog:text"]]
    assert any(t.startswith("connected") for t in texts), texts[:5]
    assert n_blueprints(rrd) == 1

    # Replay the raw log into another .rrd: it holds exactly the estimates replay computed (its
    # CSV, floats written with repr), on the same board clock.
    logs = sorted((tmp_path / "rec").glob("*.mcap"))
    assert logs
    rep, csv_path = tmp_path / "replay.rrd", tmp_path / "replay.csv"
    r = subprocess.run([EXE, "replay", *map(str, logs), "--rrd", str(rep), "--output", str(csv_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = np.loadtxt(csv_path, delimiter=",", skiprows=1, ndmin=2)
    rd = read_rrd(rep)
    t_rep = rd[OFF + style.state_path("q1")]["t"]
    np.testing.assert_array_equal(t_rep, np.round(rows[:, 0] * 1e6).astype(np.int64) * 1000)
    for j, n in enumerate(STATE_NAMES):
        np.testing.assert_array_equal(np.array(rd[OFF + style.state_path(n)]["Scalars:scalars"])[:, 0],
                                      rows[:, 1 + j])
    assert abs(len(t_rep) - len(t_rrd)) <= 5                     # the live run, give or take the cut
    assert n_blueprints(rep) == 1 and OFF + style.sensor_path("s3") in rd


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_run_cut_off_leaves_a_readable_file(tmp_path: Path, sig: signal.Signals) -> None:
    rrd = tmp_path / "cut.rrd"
    d = _daemon(["--config", str(CONFIG), "--sim", str(SCENARIO), "--sim-keep-running", "--no-stream",
                 "--rrd", str(rrd)])
    try:
        _wait_rows(rrd, PRE + style.state_path("q1"), 500, 40)
        d.send_signal(sig)
        d.wait(timeout=30)
    finally:
        if d.poll() is None:
            d.kill()
    # The view finishes the file when its input ends, even when the daemon is killed.
    end = time.monotonic() + 20
    while time.monotonic() < end:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                store = RrdReader(str(rrd)).store()      # needs the footer: a complete file
                break
            except Exception:
                time.sleep(0.3)
    else:
        pytest.fail("the .rrd never got its footer")
    assert PRE + style.state_path("q1") in store.schema().entity_paths()
    if sig == signal.SIGTERM:
        assert d.returncode == 0
    assert len(read_rrd(rrd)[PRE + style.state_path("q1")]["t"]) >= 500


def test_experiments_write_an_rrd_per_run(tmp_path: Path) -> None:
    out = tmp_path / "exp.rrd"
    r = subprocess.run([EXE, "experiments", "--only", "4.1", "--tuning", "both", "--no-plots",
                        "--rrd", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    files = sorted(tmp_path.glob("exp-*.rrd"))
    assert [f.name for f in files] == ["exp-4.1-default.rrd", "exp-4.1-paper.rrd"]
    d = read_rrd(files[0])
    n = len(d[OFF + style.state_path("q1")]["t"])
    assert n > 1000 and len(d[OFF + style.truth_path("q1")]["t"]) >= n // 5
    assert len(d[OFF + style.sensor_path("s1")]["t"]) == n and n_blueprints(files[0]) == 1
    assert any("offline run" in t[0] for t in d[OFF + style.EVENTS]["TextLog:text"])


def test_bad_rerun_settings_never_stop_the_estimator(tmp_path: Path) -> None:
    import socket

    client = EstimateClient(port=0)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        d = _daemon(["--config", str(_config(tmp_path, client.port)), "--sim", str(SCENARIO),
                     "--duration", "2", "--rrd", str(blocker / "x.rrd"), "--rerun-serve", str(port),
                     "--spawn-viewer"], env=env)
        got = list(client.iter(timeout_s=5.0))
        _, err = d.communicate(timeout=60)
    assert d.returncode == 0, err[-3000:]
    assert len(got) > 500                                          # the estimates flowed
    assert "cannot record to" in err and f"cannot listen on 127.0.0.1:{port}" in err
    assert "the daemon runs without it" in err
