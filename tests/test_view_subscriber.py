"""The view's subscriber in-process, fed by a Zenoh publisher of the test's own: a device whose
layout comes late waits and is then drawn whole, other devices are left out when asked, and
samples that are not ours are counted, not fatal."""

from __future__ import annotations

import dataclasses
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from test_rerun_offline import CONFIG, make_run

from psn_daemon.config.loader import load_config
from psn_daemon.config.rerun import RerunConfig
from psn_daemon.config.zenoh import ZenohConfig
from psn_daemon.publish import encoding as enc
from psn_daemon.publish.session import open_session
from psn_daemon.view.live import LiveView
from psn_daemon.viz import style
from psn_daemon.viz.rrd_read import read_rrd


@pytest.fixture(autouse=True)
def _strict() -> None:
    rr.set_strict_mode(True)


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def test_late_layout_other_devices_and_foreign_samples(tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    ep = _endpoint()
    pub = open_session(ZenohConfig(listen=(ep,)))
    path = tmp_path / "v.rrd"
    view = LiveView(RerunConfig(rrd=str(path)), ZenohConfig(listen=(), connect=(ep,)),
                    devices=["a"])
    q = None
    try:
        assert view.wait_connected(1, 10.0)
        assert view.wait_devices(["a"], timeout_s=0.3) == []     # no layout published yet
        run = make_run(cfg, 300)
        ka, kb = enc.keys("a"), enc.keys("b")
        dp = enc.DetailPacker(4)
        for i, (est, det, xt) in enumerate(run):
            e = enc.encode_estimate(dataclasses.replace(est, index=i))
            pub.put(ka.estimate, e)
            pub.put(kb.estimate, e)                              # not asked for
            if i % 10 == 0:
                pub.put(ka.detail, bytes(dp.pack(i, est.t_board_us, 0, det)))
            pub.put(ka.sim_truth, enc.encode_truth(est.t_board_us, xt))
        pub.put(ka.estimate, b"PSNE\x09\x00garbage")             # a version nobody knows
        pub.put("psn/a/unknown_topic", b"x")                     # not one of our keys
        pub.put(ka.event, enc.encode_event(enc.Event(0, None, 0, "WARN", "late layout")))
        time.sleep(0.5)
        assert "a" in view.devices and view.devices["a"].info is None   # waiting, not drawn
        info = enc.encode_info(enc.info_from_config(cfg, "a"))
        q = pub.declare_queryable(ka.info, lambda query: query.reply(ka.info, info))
        end = time.monotonic() + 10
        while time.monotonic() < end and not view.devices["a"].added:
            time.sleep(0.05)
    finally:
        stats = view.close()
        if q is not None:
            q.undeclare()
        pub.close()
    assert set(stats) == {"a"}
    s = stats["a"]
    assert (s.estimates, s.lost, s.details, s.truth, s.dropped) == (300, 0, 30, 300, 0)
    assert view.bad == 2
    d = read_rrd(path)
    q1 = np.array(d["/a" + style.state_path("q1")]["Scalars:scalars"])[:, 0]
    np.testing.assert_array_equal(q1, [e.x[0] for e, _, _ in run])
    assert len(d["/a" + style.sensor_path("s1")]["t"]) == 30
    assert [r[0] for r in d["/a" + style.EVENTS]["TextLog:text"]][-1] == "late layout"
    assert not any(k.startswith("/b/") for k in d)
