"""Sink registry: lazy "module:factory" table, None = not enabled, failures close what was built."""

from __future__ import annotations

import sys
import types

import pytest

from psn_daemon.errors import ConfigError
from psn_daemon.sinks import registry
from psn_daemon.sinks.base import Sink


class Closing(Sink):
    def __init__(self, name: str) -> None:
        self.name = name
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


@pytest.fixture
def fake_sinks(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    mod = types.ModuleType("psn_fake_sinks")
    mod.built = []  # type: ignore[attr-defined]

    def on(cfg, args):  # type: ignore[no-untyped-def]
        s = Closing("on")
        mod.built.append(s)  # type: ignore[attr-defined]
        return s

    def off(cfg, args):  # type: ignore[no-untyped-def]
        return None

    def broken(cfg, args):  # type: ignore[no-untyped-def]
        raise ConfigError("bad section", path="x.yaml", key="fake")

    mod.on, mod.off, mod.broken = on, off, broken  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "psn_fake_sinks", mod)
    monkeypatch.setattr(registry, "SINKS", {"on": "psn_fake_sinks:on", "off": "psn_fake_sinks:off",
                                            "broken": "psn_fake_sinks:broken",
                                            "missing": "psn_fake_sinks:nope"})
    return mod


def test_enabled_sinks_are_built_in_order_and_none_skipped(fake_sinks: types.ModuleType) -> None:
    sinks = registry.build_sinks(object(), None, ["off", "on"])
    assert [s.name for s in sinks] == ["on"]


def test_a_failing_factory_closes_the_sinks_already_built(fake_sinks: types.ModuleType) -> None:
    with pytest.raises(ConfigError, match="bad section"):
        registry.build_sinks(object(), None, ["on", "broken"])
    assert fake_sinks.built[0].closed == 1


def test_unknown_names_and_targets_are_config_errors(fake_sinks: types.ModuleType) -> None:
    with pytest.raises(ConfigError, match="unknown sink"):
        registry.build_sinks(object(), None, ["nope"])
    with pytest.raises(ConfigError, match="cannot load 'psn_fake_sinks:nope'"):
        registry.build_sinks(object(), None, ["missing"])


def test_close_sinks_survives_a_broken_close() -> None:
    class Bad(Sink):
        def close(self) -> None:
            raise RuntimeError("disk gone")

    ok = Closing("ok")
    registry.close_sinks([Bad(), ok])
    assert ok.closed == 1


def test_builtin_table_points_at_real_factories() -> None:
    for name, target in registry.available().items():
        assert callable(registry.load_factory(name, target))
