"""What `psn-daemon status` and the run status line say of the track state."""

from __future__ import annotations

import io
import json

from test_daemon_fakes import FakeBoard, psn4

from psn_daemon.cli.run import format_status
from psn_daemon.cli.status import print_status
from psn_daemon.daemon.runner import Daemon


def _doc(d: Daemon) -> dict:
    """The snapshot as the status socket sends it and a client reads it back."""
    return json.loads(json.dumps(d.snapshot(), default=str))


def test_status_shows_the_track_state_its_age_and_the_supervisor_counters() -> None:
    cfg = psn4()
    d = Daemon(cfg, "loop://")
    assert _doc(d)["track"] == {"state": None, "age_s": None, "object_class": None,
                                "object_p": None, "size": None, "size_sigma": None,
                                "candidates": ["cylinder"], "acquisitions": 0,
                                "reacquisitions": 0, "diverged": 0, "stuck_sensors": []}
    b = FakeBoard(cfg)
    d.pipeline.feed(b.info_frame() + b.samples(1500), 0)
    doc = _doc(d)
    tr = doc["track"]
    assert tr["state"] == "TRACKING" and doc["estimate"]["track"] == "TRACKING"
    assert 0.5 < tr["age_s"] == doc["estimate"]["track_age_s"] < 1.5
    assert tr["acquisitions"] == 1 and tr["reacquisitions"] == 0
    # the config's cylinder, pinned: recognised as itself while TRACKING
    assert (tr["object_class"], tr["object_p"], tr["size"], tr["size_sigma"]) == \
        ("CYLINDER", 1.0, 32.75, 0.0)
    line = format_status(doc)
    assert "TRACKING" in line and "q2   70.0" in line and "reacq 0" in line
    assert "CYLINDER r 32.8 mm" in line
    out = io.StringIO()
    print_status(doc, out)
    text = out.getvalue()
    assert "track:\n  state                  TRACKING\n" in text
    assert "  reacquisitions         0\n" in text
    assert "  object_class           CYLINDER\n" in text

    # The object leaves (the sensors see nothing): LOST with the last lock, then NO_OBJECT.
    b.x_true[2] = 5000.0
    states = []
    for _ in range(60):
        d.pipeline.feed(b.samples(50), 0)
        states.append(_doc(d)["track"]["state"])
        if states[-1] == "LOST":
            line = format_status(_doc(d))
            assert "LOST" in line and "(last lock)" in line and "no state" not in line
    assert "LOST" in states and states[-1] == "NO_OBJECT"
    doc = _doc(d)
    line = format_status(doc)
    assert "NO_OBJECT" in line and "no state" in line and "q1" not in line
    assert doc["estimate"]["x"][2] != doc["estimate"]["x"][2]       # NaN: no state
