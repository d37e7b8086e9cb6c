"""The config loader: every kind of wrong input is a ConfigError naming file, key path and the
expectation; right input becomes frozen dataclasses with the documented units."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from psn_daemon.config import load_config, loads_config
from psn_daemon.config.loader import PAPER_Q_PER_STEP
from psn_daemon.errors import ConfigError
from psn_daemon.estimation.tuning import process_noise

BASE: dict[str, Any] = {
    "spec": "psn-config/1",
    "object": {"shape": "cylinder", "radius": 32.75},
    "sensors": [
        {"name": f"s{i + 1}", "x": -30.0 + 20 * i, "y": 0.0, "alpha_deg": 75.0 + 10 * i,
         "beta1": 450000.0, "beta2": 2.0, "beta3": 1.0, "beta4": 5.0, "noise_var": 1.0}
        for i in range(4)
    ],
    "filter": {
        "rate_hz": 1000.0,
        "Q": {"model": "cwna", "accel_psd": [2000.0, 2000.0], "lambda_psd": 0.01},
        "x0": [0.0, 0.0, 80.0, 0.0, 1.0],
        "P0": [400.0, 100.0, 400.0, 100.0, 0.25],
    },
}

_DEL = object()


def _doc(path: str, value: Any) -> dict[str, Any]:
    """BASE with the value at a dotted path (``sensors.0.x``) replaced (or deleted)."""
    doc = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node: Any = doc
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    key: Any = int(last) if isinstance(node, list) else last
    if value is _DEL:
        del node[key]
    else:
        node[key] = value
    return doc


def _load(tmp_path: Path, doc: Any) -> Any:
    p = tmp_path / "psn.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(p)


# (dotted path to change, new value, key path in the error, fragment of the message)
BAD_VALUES = [
    # unknown keys
    ("filtre", {}, "filtre", "unknown key 'filtre'; did you mean 'filter'?"),
    ("object.colour", "red", "object.colour", "unknown key"),
    ("sensors.0.gain", 2.0, "sensors[0].gain", "unknown key 'gain'"),
    ("filter.Q.diag", [1, 2, 3, 4, 5], "filter.Q.diag", "unknown key 'diag'"),
    # wrong units (the key carries the unit)
    ("sensors.0.alpha", 1.5, "sensors[0].alpha", "use alpha_deg"),
    ("sensors.1.alpha_rad", 1.5, "sensors[1].alpha_rad", "use alpha_deg"),
    ("object.radius", 0.03, "object.radius", "it looks like metres; radii are in mm"),
    ("object.radius_m", 0.03, "object.radius_m", "'radius' is in mm or s already"),
    ("filter.rate", 1000.0, "filter.rate", "use rate_hz"),
    ("filter.max_gap_ms", 500, "filter.max_gap_ms", "use max_gap_s"),
    # missing keys
    ("object", _DEL, "object", "missing required key"),
    ("object.radius", _DEL, "object.radius", "missing required key"),
    ("sensors.2.x", _DEL, "sensors[2].x", "missing required key"),
    ("sensors.0.name", _DEL, "sensors[0].name", "missing required key"),
    ("sensors.3.beta4", _DEL, "sensors[3].beta4", "missing required key"),
    ("filter.Q", _DEL, "filter.Q", "missing required key (or set preset: paper)"),
    ("filter.Q.lambda_psd", _DEL, "filter.Q.lambda_psd", "missing required key"),
    # wrong types
    ("object", None, "object", "expected a mapping, got null"),
    ("sensors", {"s1": {}}, "sensors", "expected a list, got a mapping"),
    ("sensors", [], "sensors", "expected at least 1 entries"),
    ("sensors.0", "s1", "sensors[0]", "expected a mapping, got a string"),
    ("sensors.1.beta1", "lots", "sensors[1].beta1", "expected a number"),
    ("sensors.1.x", True, "sensors[1].x", "got a boolean"),
    ("sensors.0.name", 7, "sensors[0].name", "expected a non-empty string, got a number"),
    ("filter.x0", "0 0 80 0 1", "filter.x0", "expected a list, got a string"),
    ("filter.Q", [1, 2, 0.1, 0.5, 0.001], "filter.Q", "expected a mapping, got a list"),
    ("filter.R", "one", "filter.R", "expected a number"),
    # out of range / wrong size / bad choice
    ("object.radius", 0.0, "object.radius", "expected a value > 0.0"),
    ("object.radius", 900.0, "object.radius", "between 1 and 500 mm"),
    ("object.shape", "cube", "object.shape", "expected one of cylinder"),
    ("sensors.0.x", 5000.0, "sensors[0].x", "|x| <= 1000 mm"),
    ("sensors.0.alpha_deg", 400.0, "sensors[0].alpha_deg", "<= 360.0"),
    ("sensors.0.beta1", -1.0, "sensors[0].beta1", "> 0.0"),
    ("sensors.0.beta2", 0.0, "sensors[0].beta2", "> 0.0"),
    ("sensors.0.beta2", 20.0, "sensors[0].beta2", "<= 10.0"),
    ("sensors.2.beta3", 2.0, "sensors[2].beta3", "beta3 <= 1.5"),
    ("sensors.0.beta4", -200.0, "sensors[0].beta4", ">= -100.0"),
    ("sensors.0.noise_var", 0.0, "sensors[0].noise_var", "> 0.0"),
    ("sensors.0.beta1", float("nan"), "sensors[0].beta1", "expected a finite number"),
    ("sensors.0.beta1", float("inf"), "sensors[0].beta1", "expected a finite number"),
    ("sensors.0.x", 10 ** 400, "sensors[0].x", "expected a finite number"),
    ("sensors.1.name", "s1", "sensors[1].name", "duplicate sensor name 's1' (first used at "
                                                "sensors[0].name)"),
    ("sensors.1.name", "left finger", "sensors[1].name", "letters, digits"),
    ("sensors.1.name", "a,b", "sensors[1].name", "letters, digits"),
    ("filter.rate_hz", 0.5, "filter.rate_hz", ">= 1.0"),
    ("filter.x0", [0, 0, 80, 0], "filter.x0", "expected a list of 5 numbers, got 4"),
    ("filter.P0", [1, 1, 0, 1, 1], "filter.P0[2]", "> 0.0"),
    ("filter.R", [1.0, 1.0, 1.0], "filter.R", "expected a list of 4 numbers"),
    ("filter.R", -1.0, "filter.R", "> 0.0"),
    ("filter.R", {"s1": 1, "s2": 1, "s3": 1}, "filter.R.s4", "missing required key"),
    ("filter.R", {"s1": 1, "s2": 1, "s3": 1, "s4": 1, "s5": 1}, "filter.R.s5", "unknown key"),
    ("filter.preset", "fast", "filter.preset", "expected one of default, paper"),
    ("filter.Q.model", "singer", "filter.Q.model", "expected one of cwna, per_step"),
    ("filter.Q.accel_psd", [1.0], "filter.Q.accel_psd", "list of 2 numbers"),
    ("filter.gate_mahalanobis2", -3.0, "filter.gate_mahalanobis2", "> 0.0"),
    ("filter.max_gap_s", 0.0, "filter.max_gap_s", "> 0.0"),
    ("spec", "psn-config/2", "spec", "expected 'psn-config/1'"),
]


@pytest.mark.parametrize(("path", "value", "key", "fragment"), BAD_VALUES,
                         ids=[f"{c[0]}={c[1]!r}"[:40] for c in BAD_VALUES])
def test_bad_value_is_rejected_naming_file_key_and_expectation(tmp_path: Path, path: str,
                                                               value: Any, key: str,
                                                               fragment: str) -> None:
    with pytest.raises(ConfigError) as ei:
        _load(tmp_path, _doc(path, value))
    err = ei.value
    assert err.path == str(tmp_path / "psn.yaml")
    assert err.key == key
    assert fragment in str(err)
    assert str(err).startswith(f"{tmp_path / 'psn.yaml'}: {key}: ")


BAD_TEXT = [
    ("", "<top level>: expected a mapping, got null"),
    ("- 1\n- 2\n", "<top level>: expected a mapping, got a list"),
    ("object: [1, 2\n", "malformed YAML at line 2"),
    ("object:\n  radius: 30\n   shape: cylinder\n", "malformed YAML at line 3"),
    ("object:\n\tradius: 30\n", "malformed YAML at line 2"),
    ("object: {radius: 30}\nobject: {radius: 40}\n", "duplicate key 'object' (first at line 1)"),
    ("object:\n  radius: 30\n  radius: 0.03\n", "malformed YAML at line 3, column 3: duplicate key"),
    ("object: !!python/object:os.system {}\n", "malformed YAML"),
]


@pytest.mark.parametrize(("text", "fragment"), BAD_TEXT)
def test_malformed_yaml_is_rejected_with_its_line(tmp_path: Path, text: str, fragment: str) -> None:
    p = tmp_path / "psn.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=None) as ei:
        load_config(p)
    assert str(ei.value).startswith(str(p)) and fragment in str(ei.value)
    with pytest.raises(ConfigError) as ei2:          # the text loader says the same
        loads_config(text, source="recorded.yaml")
    assert str(ei2.value).startswith("recorded.yaml") and fragment in str(ei2.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read file"):
        load_config(tmp_path / "absent.yaml")
    p = tmp_path / "latin1.yaml"
    p.write_bytes(b"object: {radius: 30}  # \xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(p)


def test_valid_config_becomes_frozen_dataclasses_in_internal_units(tmp_path: Path) -> None:
    cfg = _load(tmp_path, BASE)
    assert cfg.sensor_names == ("s1", "s2", "s3", "s4")
    s2 = cfg.sensors[1]
    assert s2.alpha == pytest.approx(math.radians(85.0))
    assert s2.beta == (450000.0, 2.0, 1.0, 5.0)
    assert cfg.object.radius == 32.75
    assert cfg.filter.process_noise.model == "cwna" and cfg.filter.r is None
    assert np.array_equal(cfg.r_diag(), np.ones(4))
    assert cfg.filter.max_gap_s == 0.5 and cfg.filter.gate_mahalanobis2 is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.object.radius = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s2.x = 0.0  # type: ignore[misc]
    # ^S2 T_G maps the face centre to the origin and the line of sight onto w.
    T = s2.transform()
    assert np.allclose(T @ [s2.x, s2.y, 1.0], [0, 0, 1])
    ahead = [s2.x + 10 * math.cos(s2.alpha), s2.y + 10 * math.sin(s2.alpha), 1.0]
    assert np.allclose(T @ ahead, [0, 10, 1])


def test_x0_is_optional_and_a_bare_filter_without_it_says_the_supervisor_starts_it(
        tmp_path: Path) -> None:
    from psn_daemon.estimation.ekf import Ekf
    from psn_daemon.estimation.fast_ekf import FastEkf
    from psn_daemon.estimation.supervisor import Supervisor

    cfg = _load(tmp_path, _doc("filter.x0", _DEL))
    assert cfg.filter.x0 is None and cfg.filter.p0 == (400.0, 100.0, 400.0, 100.0, 0.25)
    assert _load(tmp_path, BASE).filter.start_state() == (0.0, 0.0, 80.0, 0.0, 1.0)
    y = np.full(4, 100.0)
    for cls in (Ekf, FastEkf):
        f = cls(cfg)                                   # builds; a start is needed to step
        with pytest.raises(ConfigError, match=r"filter\.x0: not set.*supervisor"):
            f.step(0.0, y)
        with pytest.raises(ConfigError, match=r"filter\.x0: not set.*supervisor"):
            f.reset()
        f.reset(x0=np.array([0.0, 0.0, 80.0, 0.0, 1.0]))
        f.step(0.0, y)                                 # a given start is enough
        assert np.isfinite(f.x).all()
    # the supervisor needs none: it acquires from the data
    from psn_daemon.messages import TrackState
    sup = Supervisor(cfg, use_x0=False)
    assert sup.step(0.0, y) == TrackState.ACQUIRING and np.isfinite(sup.published()[0]).all()


def test_paper_preset_reproduces_the_papers_Q_and_R_at_1khz(tmp_path: Path) -> None:
    doc = _doc("filter.Q", _DEL)
    doc["filter"]["preset"] = "paper"
    cfg = _load(tmp_path, doc)
    assert np.array_equal(cfg.r_diag(), np.ones(4))
    Q = process_noise(cfg.filter.process_noise, 1e-3)
    assert np.allclose(Q, np.diag(PAPER_Q_PER_STEP), rtol=1e-12, atol=0)
    assert np.allclose(process_noise(cfg.filter.process_noise, 2e-3), 2 * Q)   # scales with tau


def test_cwna_Q_scales_with_tau(tmp_path: Path) -> None:
    cfg = _load(tmp_path, BASE)
    tau = 0.002
    Q = process_noise(cfg.filter.process_noise, tau)
    q = 2000.0
    assert Q[0, 0] == pytest.approx(q * tau ** 3 / 3) and Q[0, 1] == pytest.approx(q * tau ** 2 / 2)
    assert Q[1, 1] == pytest.approx(q * tau) and Q[4, 4] == pytest.approx(0.01 * tau)
    assert np.array_equal(Q, Q.T) and Q[0, 2] == 0


@pytest.mark.parametrize(("r", "expected"), [
    (2.0, [2.0] * 4),
    ([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0]),
    ({"s4": 4.0, "s1": 1.0, "s2": 2.0, "s3": 3.0}, [1.0, 2.0, 3.0, 4.0]),
])
def test_R_scalar_list_or_per_sensor(tmp_path: Path, r: Any, expected: list[float]) -> None:
    cfg = _load(tmp_path, _doc("filter.R", r))
    assert cfg.r_diag().tolist() == expected


def test_exponent_floats_without_a_dot_are_numbers(tmp_path: Path) -> None:
    p = tmp_path / "psn.yaml"
    p.write_text(yaml.safe_dump(BASE, sort_keys=False).replace("450000.0", "45e4"))
    assert load_config(p).sensors[0].beta[0] == 450000.0


def test_shipped_config_and_loads_config_agree(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parent.parent
    path = root / "config" / "psn4.yaml"
    a = load_config(path)
    b = loads_config(path.read_text(), source="x", base_dir=path.parent)
    assert a.sensors == b.sensors and a.filter == b.filter and a.object == b.object
