"""Scenario files (spec: psn-scenario/1): the shipped ones load, bad ones fail clearly."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

from psn_daemon.errors import ConfigError
from psn_daemon.sim import scenario as scenario_mod
from psn_daemon.sim.scenario import load_scenario, loads_scenario
from psn_daemon.sim.trajectories import KeyframeReflectance, Piecewise, SinusoidApproach

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
SHIPPED = ("paper_4_1_stationary", "paper_4_2_black_white", "paper_4_3_sinusoid", "path_example")

MINIMAL = """
spec: psn-scenario/1
name: t
duration_s: 5
trajectory: {kind: stationary, q1: 0, q2: 70}
"""


def _load(text: str):
    return loads_scenario(text, source="s.yaml", base_dir=SCEN)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name: str) -> None:
    sc = load_scenario(SCEN / f"{name}.yaml")
    assert sc.name == name
    assert sc.config_path.resolve() == (ROOT / "config" / "psn4.yaml").resolve()
    assert sc.duration_s > 0


def test_defaults() -> None:
    sc = _load(MINIMAL)
    assert sc.seed == 0 and sc.description == ""
    assert sc.truth.kind == "fig2" and sc.truth.noise_rms_mv == 1.0
    assert float(sc.reflectance.value(3.0)) == 1.0
    assert sc.config_path == SCEN / "../psn4.yaml"


def test_sinusoid_and_piecewise_parse() -> None:
    sc = load_scenario(SCEN / "paper_4_3_sinusoid.yaml")
    assert isinstance(sc.trajectory, SinusoidApproach)
    assert sc.trajectory.amplitude == 8.0 and sc.trajectory.frequency_hz == 0.5
    assert isinstance(sc.reflectance, KeyframeReflectance)
    pe = load_scenario(SCEN / "path_example.yaml")
    assert isinstance(pe.trajectory, Piecewise)
    q1, _, q2, _ = pe.trajectory.state(np.array([0.0, 3.0, 12.0]))
    np.testing.assert_allclose(q1, [10.0, 10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(q2, [120.0, 90.0, 55.0])


@pytest.mark.parametrize(("spec", "match"), [
    ("psn-scenario/2", "unsupported scenario spec"),
    ("psn-scenario/1.5", "newer than this psn"),
    ("psn-config/1", "not a psn scenario spec"),
    ("scenario", "not a psn scenario spec"),
])
def test_spec_rejected(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as ei:
        _load(MINIMAL.replace("psn-scenario/1", spec))
    assert "s.yaml: spec:" in str(ei.value)


def test_spec_minor_of_same_major_accepted() -> None:
    assert _load(MINIMAL.replace("psn-scenario/1", "psn-scenario/1.0")).name == "t"


def test_missing_spec() -> None:
    with pytest.raises(ConfigError, match=r"s.yaml: spec: missing required key"):
        _load(MINIMAL.replace("spec: psn-scenario/1", ""))


@pytest.mark.parametrize(("patch", "match"), [
    ("duration: 5", r"duration: unknown key 'duration'; this key takes its unit in the name: "
                    r"use duration_s"),
    ("duration_s: -1", r"duration_s: expected a value > 0.0 \(in s\)"),
    ("duration_s: fast", r"duration_s: expected a number \(in s\), got a string"),
    ("trajectory: {kind: circle}", r"trajectory.kind: expected one of stationary, sinusoid, piecewise"),
    ("trajectory: {kind: stationary, q1: 0}", r"trajectory.q2: missing required key"),
    ("trajectory: {kind: piecewise, waypoints: [{t: 1, q1: 0, q2: 60}, {t: 1, q1: 0, q2: 70}]}",
     r"trajectory.waypoints\[1\].t: times must increase"),
    ("trajectory: {kind: piecewise, interpolation: cubic, waypoints: [{t: 0, q1: 0, q2: 60}]}",
     r"trajectory.interpolation: expected one of linear, smooth"),
    ("trajectory: {kind: stationary, q1: 0, q2: 0.07}\nreflectance: {kind: constant, value: -1}",
     r"reflectance.value: expected a value > 0.0"),
    ("trajectory: {kind: stationary, q1: 0, q2: 70}\ntruth: {kind: eq1, near_field_mm: 3}",
     r"truth.near_field_mm: only allowed with kind: fig2"),
    ("trajectory: {kind: stationary, q1: 0, q2: 70}\ntruth: {noise: 1}",
     r"truth.noise: unknown key 'noise'"),
    ("trajectory: {kind: stationary, q1: 0, q2: 70}\nwidget: {}", r"widget: unknown key 'widget'"),
])
def test_bad_values_name_file_and_key(patch: str, match: str) -> None:
    lines = MINIMAL.strip().splitlines()
    key = patch.split(":")[0]
    text = "\n".join(ln for ln in lines if not ln.startswith(key.split("_")[0])) + "\n" + patch
    with pytest.raises(ConfigError, match=match) as ei:
        _load(text)
    assert str(ei.value).startswith("s.yaml: ")


def test_malformed_yaml_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("spec: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: malformed YAML at line"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="cannot read file"):
        load_scenario(tmp_path / "absent.yaml")


def test_extension_sections(monkeypatch: pytest.MonkeyPatch) -> None:
    """Extra sections are parsed by registered "module:function" parsers (like the config's)."""
    mod = types.ModuleType("_psn_test_sections")

    def parse_board(node):
        f = node.mapping(optional=("adc_bits",))
        return {"adc_bits": f.get("adc_bits").as_int(lo=1) if "adc_bits" in f else 12}

    mod.parse_board = parse_board  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "_psn_test_sections", mod)
    monkeypatch.setitem(scenario_mod.SCENARIO_SECTIONS, "gadget", "_psn_test_sections:parse_board")
    assert _load(MINIMAL).sections["gadget"] == {"adc_bits": 12}
    assert _load(MINIMAL + "gadget: {adc_bits: 10}\n").sections["gadget"] == {"adc_bits": 10}
    with pytest.raises(ConfigError, match=r"gadget.adc_bit: unknown key"):
        _load(MINIMAL + "gadget: {adc_bit: 10}\n")
