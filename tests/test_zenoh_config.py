"""The ``zenoh:`` section and ``psn-daemon run``'s Zenoh options: safe defaults, every key
checked with a clear error, and the sections Zenoh itself checks (tls, access_control)."""

from __future__ import annotations

import argparse

import pytest
import yaml
from test_daemon_fakes import PSN4

from psn_daemon.config import loads_config
from psn_daemon.config.zenoh import (
    DEFAULT_LISTEN,
    ZenohConfig,
    add_run_arguments,
    check_endpoint,
    default_device,
    with_arguments,
)
from psn_daemon.errors import ConfigError


def with_section(section: object) -> ZenohConfig:
    doc = yaml.safe_load(PSN4.read_text())
    doc["zenoh"] = section
    doc.pop("calibration", None)
    return loads_config(yaml.safe_dump(doc), base_dir=PSN4.parent).sections["zenoh"]


def test_defaults_keep_everything_on_the_host() -> None:
    zc = with_section({})
    assert zc == with_section(None)
    assert zc.enabled and zc.mode == "peer" and not zc.multicast_scouting
    assert zc.listen == DEFAULT_LISTEN == ("tcp/127.0.0.1:7447",) and zc.connect == ()
    assert zc.device == default_device() and zc.detail_rate_hz == 200.0
    assert zc.tls is None and zc.access_control is None


def test_every_key_parses() -> None:
    zc = with_section({"enabled": False, "device": "left-1", "mode": "client",
                       "listen": ["tcp/[::1]:7448", "unixsock-stream//tmp/psn.sock"],
                       "connect": ["tls/router.local:7447"], "multicast_scouting": True,
                       "detail_rate_hz": 50, "tls": {"root_ca_certificate": "ca.pem"},
                       "access_control": {"enabled": True, "default_permission": "deny"}})
    assert zc == ZenohConfig(enabled=False, device="left-1", mode="client",
                             listen=("tcp/[::1]:7448", "unixsock-stream//tmp/psn.sock"),
                             connect=("tls/router.local:7447",), multicast_scouting=True,
                             detail_rate_hz=50.0, tls={"root_ca_certificate": "ca.pem"},
                             access_control={"enabled": True, "default_permission": "deny"})
    assert with_section({"listen": None}).listen == ()
    assert with_section({"detail_rate_hz": None}).detail_rate_hz is None


@pytest.mark.parametrize("section, message", [
    ({"device": "a/b"}, "zenoh.device: device name 'a/b'"),
    ({"device": ""}, "zenoh.device: expected a non-empty string"),
    ({"mode": "router"}, "zenoh.mode: expected one of peer, client"),
    ({"mode": "client"}, "mode client needs a connect endpoint"),
    ({"listen": ["127.0.0.1:7447"]}, "zenoh.listen[0]: expected a Zenoh endpoint"),
    ({"listen": ["tcp/127.0.0.1"]}, "expected tcp/<host>:<port>"),
    ({"listen": ["tcp/127.0.0.1:70000"]}, "port from 0 to 65535"),
    ({"connect": ["tcp/::1:7447"]}, "IPv6 addresses go in brackets"),
    ({"connect": ["tcp/a:1", "tcp/a:1"]}, "zenoh.connect: duplicate endpoint"),
    ({"listen": "tcp/127.0.0.1:7447"}, "zenoh.listen: expected a list"),
    ({"detail_rate_hz": 0}, "expected a value > 0.0 (in Hz)"),
    ({"tls": ["x"]}, "zenoh.tls: expected a mapping"),
    ({"enabled": "yes"}, "zenoh.enabled: expected true or false"),
    ({"port": 7447}, "zenoh.port: unknown key"),
])
def test_bad_values_are_clear_errors(section: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=_re(message)):
        with_section(section)


def _re(text: str) -> str:
    import re
    return re.escape(text)


def test_endpoint_forms() -> None:
    for ok in ("tcp/127.0.0.1:0", "udp/[fe80::1%eth0]:7447", "quic/host:1#iface=lo",
               "tcp/localhost:7447?prio=1"):
        assert check_endpoint(ok) == ok
    for bad in ("", "tcp", "/127.0.0.1:1", "TCP/1.2.3.4:5", "tcp/1.2.3.4:port"):
        with pytest.raises(ValueError):
            check_endpoint(bad)


def test_command_line_options_replace_the_config() -> None:
    ap = argparse.ArgumentParser()
    add_run_arguments(ap)
    base = ZenohConfig(device="a", connect=("tcp/h:1",))
    assert with_arguments(base, ap.parse_args([])) == base
    assert with_arguments(base, None) == base
    a = ap.parse_args(["--zenoh-listen", "tcp/127.0.0.1:7500", "--zenoh-listen",
                       "tcp/[::1]:7500", "--zenoh-connect", "tcp/10.0.0.2:7447",
                       "--zenoh-device", "right"])
    zc = with_arguments(base, a)
    assert zc.listen == ("tcp/127.0.0.1:7500", "tcp/[::1]:7500")
    assert zc.connect == ("tcp/10.0.0.2:7447",) and zc.device == "right" and zc.enabled
    assert not with_arguments(base, ap.parse_args(["--no-zenoh"])).enabled
    with pytest.raises(ConfigError, match="--zenoh-connect: expected a Zenoh endpoint"):
        with_arguments(base, ap.parse_args(["--zenoh-connect", "10.0.0.2:7447"]))
    with pytest.raises(ConfigError, match="--zenoh-device"):
        with_arguments(base, ap.parse_args(["--zenoh-device", "a*"]))


def test_zenoh_itself_checks_the_passed_through_sections() -> None:
    pytest.importorskip("zenoh")
    from psn_daemon.publish.session import zenoh_config

    zenoh_config(ZenohConfig(tls={"root_ca_certificate": "/nonexistent/ca.pem"},
                             access_control={"enabled": False}))
    with pytest.raises(ConfigError, match=r"zenoh\.tls: Zenoh refuses the value: .*bogus"):
        zenoh_config(ZenohConfig(tls={"bogus": 1}))
    with pytest.raises(ConfigError, match=r"zenoh\.access_control"):
        zenoh_config(ZenohConfig(access_control={"enabled": "maybe"}))


def test_the_documented_examples_are_accepted_by_zenoh() -> None:
    """Every ``zenoh:`` YAML block of docs/observers.md parses and Zenoh takes its sections."""
    pytest.importorskip("zenoh")
    import re

    from psn_daemon.publish.session import zenoh_config

    text = (PSN4.parents[1] / "docs" / "observers.md").read_text()
    blocks = [b for b in re.findall(r"```yaml\n(.*?)```", text, re.S) if b.startswith("zenoh:")]
    assert len(blocks) >= 3
    for b in blocks:
        section = yaml.safe_load(b)["zenoh"]
        zc = with_section(section)
        assert zc.tls == section.get("tls") and zc.access_control == section.get("access_control")
        zenoh_config(zc)
