"""The markdown writer behind every ``--markdown``: a tool replaces its own section only."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest

from psn_daemon.report_markdown import (
    command_line,
    render_section,
    replace_section,
    table,
    write_section,
)

WHEN = dt.datetime(2030, 1, 2, 3, 4, tzinfo=dt.UTC)


def _section(key: str, body: str) -> str:
    return render_section(key, f"title {key}", body, command=f"python tools/{key}.py",
                          when=WHEN, machine="Test CPU, 2 logical CPUs", commit="abc1234")


def test_write_section_replaces_its_own_and_keeps_the_others(tmp_path: Path) -> None:
    page = tmp_path / "docs" / "bench.md"
    write_section(page, "alpha", "Alpha", "alpha one", argv=["tools/alpha.py"], page_title="Bench",
                  intro="Hand-written intro.")
    write_section(page, "beta", "Beta", "beta one", argv=["tools/beta.py", "--rounds", "3"])
    # text a person adds outside the markers, between and after the sections
    page.write_text(page.read_text().replace("<!-- BEGIN beta", "A note between.\n\n<!-- BEGIN beta")
                    + "\nTrailing note.\n")
    before = page.read_text()

    write_section(page, "alpha", "Alpha", "alpha two", argv=["tools/alpha.py", "--steps", "9"])
    after = page.read_text()

    assert "alpha two" in after and "alpha one" not in after
    assert "tools/alpha.py --steps 9`" in after
    assert after.startswith("# Bench\n\nHand-written intro.\n")
    # everything from the end of alpha's section on is byte-identical
    tail = before[before.index("<!-- END alpha -->"):]
    assert after.endswith(tail)
    assert after.count("<!-- BEGIN alpha") == 1 and after.count("<!-- BEGIN beta") == 1
    assert after.index("alpha two") < after.index("A note between.") < after.index("beta one")


def test_replace_section_keeps_bytes_outside_and_appends_a_new_key() -> None:
    page = "# P\n\nintro\n\n" + _section("a", "old a") + "\nmiddle\n\n" + _section("b", "b body") + "end\n"
    new = replace_section(page, "a", _section("a", "new a"))
    assert new == page.replace("old a", "new a")
    added = replace_section(new, "c", _section("c", "c body"))
    assert added.startswith(new) and added.endswith(_section("c", "c body"))
    # a key that is a prefix of another's is its own section
    assert replace_section(page, "b", _section("b", "B")).count("old a") == 1


def test_section_states_date_machine_and_command() -> None:
    s = _section("k", "| a |\n|---|")
    assert "2030-01-02 03:04 UTC" in s and "Test CPU, 2 logical CPUs" in s
    assert "Command: `python tools/k.py`" in s and "abc1234" in s


def test_broken_pages_are_refused_not_clobbered() -> None:
    unclosed = "# P\n\n" + _section("a", "x").replace("<!-- END a -->", "")
    with pytest.raises(ValueError, match="no closing"):
        replace_section(unclosed, "a", _section("a", "y"))
    doubled = _section("a", "x") + _section("a", "x")
    with pytest.raises(ValueError, match="2 times"):
        replace_section(doubled, "a", _section("a", "y"))
    with pytest.raises(ValueError, match="section key"):
        replace_section("", "a b", "")


def test_table_and_command_line() -> None:
    assert table(("m", "µs"), [(4, "1|2")], align="lr") == "| m | µs |\n|:---|---:|\n| 4 | 1\\|2 |"
    with pytest.raises(ValueError):
        table(("a", "b"), [(1,)])
    assert command_line(["tools/bench_x.py", "--m", "4 16"], python="python") == \
        "python tools/bench_x.py --m '4 16'"
    assert command_line(["/usr/bin/psn-daemon", "experiments", "--markdown"]) == \
        "psn-daemon experiments --markdown"


def test_experiments_markdown_writes_its_section_and_keeps_the_page(tmp_path: Path) -> None:
    from psn_daemon.cli.main import main

    page = tmp_path / "experiments.md"
    page.write_text("# Experiments\n\nHand-written intro.\n")
    assert main(["experiments", "--only", "4.1", "--tuning", "default", "--no-plots",
                 "--markdown", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# Experiments\n\nHand-written intro.\n\n<!-- BEGIN experiments")
    assert "| 4.1 | max position error, 2nd half | < 0.5 mm |" in text
    assert text.rstrip().endswith("<!-- END experiments -->")
