"""What a terminal user meets first: ``--version``, a ``--help`` that needs none of the numerical
stack, progress bars only on a terminal, and generated files under ``out/``.

Start-up times are measured by ``tools/bench_startup.py``, not here.
"""

from __future__ import annotations

import fcntl
import importlib.util
import io
import json
import os
import pty
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path

import pytest

from psn_daemon import progress as progress_mod
from psn_daemon.cli.main import COMMANDS, build_parser, main
from psn_daemon.progress import progress, set_quiet, track

ROOT = Path(__file__).resolve().parent.parent
#: what no ``--help`` may import: the numerical, plotting and I/O stacks, the YAML loader, and
#: the project's modules that need them or open sockets (the status server, the sinks' base)
HEAVY = ("numpy", "scipy", "rerun", "pyarrow", "matplotlib", "mcap", "serial", "yaml", "ctypes",
         "psn_daemon.config.validate", "psn_daemon.config.loader", "psn_daemon.daemon.status_server",
         "psn_daemon.sinks.base")

_HELP_CODE = """
import contextlib, io, json, sys
from psn_daemon.cli.main import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main(sys.argv[1:])
    except SystemExit as e:
        assert e.code == 0, e.code
print(json.dumps({"text": out.getvalue(), "modules": sorted(sys.modules)}))
"""


def _help(argv: list[str]) -> tuple[str, set[str]]:
    """The help text of ``psn-daemon *argv`` and the modules it imported, in a fresh process."""
    r = subprocess.run([sys.executable, "-c", _HELP_CODE, *argv], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    return doc["text"], set(doc["modules"])


def test_version_prints_the_installed_version() -> None:
    r = subprocess.run([sys.executable, "-m", "psn_daemon.cli.main", "--version"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"psn-daemon {version('psn-daemon')}\n"


def test_version_needs_no_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.split() == ["psn-daemon", version("psn-daemon")]


def test_help_imports_every_command_module_and_no_heavy_one() -> None:
    text, mods = _help(["--help"])
    assert "usage: psn-daemon" in text and all(c in text for c in COMMANDS), text
    assert sorted(m for m in HEAVY if m in mods) == []
    assert {m for m in COMMANDS.values() if importlib.util.find_spec(m)} <= mods


def test_help_before_a_command_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help", "run"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: psn-daemon [-h]"), text
    assert all(f"    {c} " in text for c in COMMANDS if importlib.util.find_spec(COMMANDS[c])), text


@pytest.mark.parametrize("command", list(COMMANDS))
def test_help_of_a_command_imports_its_module_alone_and_no_heavy_one(command: str) -> None:
    if importlib.util.find_spec(COMMANDS[command]) is None:
        pytest.skip(f"{COMMANDS[command]} is not installed")
    text, mods = _help([command, "--help"])
    assert f"usage: psn-daemon {command}" in text, text
    if command == "run":
        assert "--sim SCENARIO" in text and "--rrd" in text and "--status-socket" in text, text
    assert sorted(m for m in HEAVY if m in mods) == []
    others = {m for c, m in COMMANDS.items() if c != command}
    assert sorted(others & mods) == []


def test_every_command_is_offered_and_takes_quiet_after_it() -> None:
    p = build_parser()
    for cmd in COMMANDS:
        with pytest.raises(SystemExit):
            p.parse_args([cmd, "--help"])
    assert p.parse_args(["-q", "status"]).quiet is True
    assert p.parse_args(["status", "--quiet"]).quiet is True
    assert p.parse_args(["status"]).quiet is False


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def not_quiet() -> Iterator[None]:
    set_quiet(False)
    yield
    set_quiet(False)


def _run_bar(monkeypatch: pytest.MonkeyPatch, out: io.StringIO, err: io.StringIO,
             **kw: object) -> str:
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(sys, "stderr", err)
    with progress(40, desc="work", unit="row", delay_s=0.0, **kw) as bar:  # type: ignore[arg-type]
        for _ in range(4):
            time.sleep(0.3)  # the bar redraws at most 4 times a second
            bar.update(10)
    return err.getvalue()


def test_progress_draws_count_rate_and_time_left_on_a_terminal(
        monkeypatch: pytest.MonkeyPatch, not_quiet: object) -> None:
    text = _run_bar(monkeypatch, _Tty(), _Tty())
    assert "work" in text and "40/40" in text and "row/s" in text
    assert "<" in text  # tqdm's elapsed<remaining


@pytest.mark.parametrize("out_tty, err_tty", [(False, False), (True, False), (False, True)])
def test_progress_is_silent_unless_stdout_and_stderr_are_terminals(
        monkeypatch: pytest.MonkeyPatch, not_quiet: object, out_tty: bool, err_tty: bool) -> None:
    out = _Tty() if out_tty else io.StringIO()
    err = _Tty() if err_tty else io.StringIO()
    assert _run_bar(monkeypatch, out, err) == ""
    assert out.getvalue() == ""
    assert not progress_mod.enabled()


def test_quiet_silences_progress_on_a_terminal(monkeypatch: pytest.MonkeyPatch,
                                               not_quiet: object) -> None:
    assert _run_bar(monkeypatch, _Tty(), _Tty(), quiet=True) == ""
    set_quiet(True)
    assert _run_bar(monkeypatch, _Tty(), _Tty()) == ""


def test_track_yields_every_item_whether_drawn_or_not(monkeypatch: pytest.MonkeyPatch,
                                                     not_quiet: object) -> None:
    assert list(track(iter(range(5)), desc="x")) == [0, 1, 2, 3, 4]
    monkeypatch.setattr(sys, "stdout", _Tty())
    monkeypatch.setattr(sys, "stderr", err := _Tty())
    got = []
    for i in track(range(3), desc="x", delay_s=0.0):
        time.sleep(0.3)
        got.append(i)
    assert got == [0, 1, 2] and "2/3" in err.getvalue()


def test_write_prints_a_line_above_the_bar_or_plainly_without_one(
        monkeypatch: pytest.MonkeyPatch, not_quiet: object) -> None:
    monkeypatch.setattr(sys, "stdout", out := _Tty())
    monkeypatch.setattr(sys, "stderr", err := _Tty())
    with progress(2, desc="work", delay_s=0.0) as bar:
        bar.update(1)
        drawn = len(err.getvalue())
        bar.write("a result")
        assert out.getvalue() == "a result\n"
        assert len(err.getvalue()) > drawn  # the bar was cleared and redrawn around the line
    monkeypatch.setattr(sys, "stdout", plain := io.StringIO())
    with progress(2, desc="work", delay_s=0.0) as bar:
        bar.write("a result")
    assert plain.getvalue() == "a result\n"


def _on_pty(argv: list[str], cwd: Path) -> tuple[int, str]:
    """Run ``argv`` with stdout and stderr on a pseudo-terminal 120 columns wide."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    env = {**os.environ, "PSN_PROGRESS_DELAY_S": "0"}  # a bar from the start, however fast
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=cwd,
                            env=env)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return proc.wait(timeout=120), b"".join(chunks).decode("utf-8", "replace")


@pytest.mark.parametrize("quiet", [False, True])
def test_experiments_show_progress_on_a_terminal_unless_quiet(tmp_path: Path, quiet: bool) -> None:
    argv = [sys.executable, "-m", "psn_daemon.cli.main", *(["--quiet"] if quiet else []),
            "experiments", "--only", "4.1", "--tuning", "both", "--no-plots"]
    rc, text = _on_pty(argv, tmp_path)
    assert rc == 0 and "max position error" in text, text
    assert ("run/s" in text or "s/run" in text) is not quiet, text


def test_experiments_without_a_terminal_print_no_progress(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "psn_daemon.cli.main", "experiments", "--only", "4.1",
                        "--tuning", "default", "--no-plots"], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120, env={**os.environ, "PSN_PROGRESS_DELAY_S": "0"})
    assert "max position error" in r.stdout
    assert "\r" not in r.stdout + r.stderr and "run/s" not in r.stderr


def test_experiments_write_their_plots_under_out(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    assert build_parser().parse_args(["experiments"]).out == Path("out") / "experiments"
    monkeypatch.chdir(tmp_path)
    t0 = time.time()
    main(["experiments", "--only", "4.1", "--tuning", "default"])
    made = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert made and all(p.parts[:2] == ("out", "experiments") for p in made), made
    assert all(p.suffix == ".png" and (tmp_path / p).stat().st_mtime >= t0 - 1 for p in made)


def test_replay_progress_total_is_the_recorded_raw_segments(tmp_path: Path) -> None:
    from test_replay import live_run

    from psn_daemon.config import load_config
    from psn_daemon.offline import mcap_log
    from psn_daemon.offline.replay import raw_segment_count, replay

    _, files = live_run(tmp_path, n=800, rotate_mb=0.02)
    assert len(files) > 1
    done = replay(files, load_config(ROOT / "config" / "psn4.yaml"))
    assert raw_segment_count(mcap_log.order_files(files)) == done.raw_segments > 0
    # A file cut off by a crash has no summary: no total, so the bar shows count and rate only.
    data = files[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert raw_segment_count(mcap_log.order_files([cut])) is None


#: bench_protocol's smallest run (under a second): two progress bars, every line through them
BENCH_PROTOCOL = [sys.executable, str(ROOT / "tools" / "bench_protocol.py"), "--repeats", "1",
                  "--frames", "1000", "--hostile-kib", "1"]


@pytest.mark.parametrize("quiet", [False, True])
def test_a_benchmark_tool_shows_progress_on_a_terminal_unless_quiet(tmp_path: Path,
                                                                    quiet: bool) -> None:
    _, text = _on_pty([*BENCH_PROTOCOL, *(["--quiet"] if quiet else [])], tmp_path)
    assert "headroom" in text and "hostile-input worst case" in text, text
    assert ("family/s" in text or "s/family" in text) is not quiet, text
    assert ("figure/s" in text or "s/figure" in text) is not quiet, text


def test_a_benchmark_tool_without_a_terminal_prints_only_its_results(tmp_path: Path) -> None:
    r = subprocess.run(BENCH_PROTOCOL, capture_output=True, text=True, cwd=tmp_path, timeout=60,
                       env={**os.environ, "PSN_PROGRESS_DELAY_S": "0"})
    assert "hostile-input worst case" in r.stdout and "4-channel StreamDecoder" in r.stdout
    assert r.stderr == "" and "\r" not in r.stdout
