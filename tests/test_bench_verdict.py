"""The end-to-end benchmark's verdict on a sink's cost (``tools/bench_e2e.py``): a ratio of
the loop p99 with its bootstrap interval, and ok / MISSED / undecided from it. A user reads
this line to decide whether an observer (the rerun view, the recorder) may stay on next to the
controller."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_e2e", ROOT / "tools" / "bench_e2e.py")
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
sys.modules["bench_e2e"] = bench     # its dataclasses look their module up there
_spec.loader.exec_module(bench)


def _rounds(n: int, factor: float, noise: float, seed: int) -> tuple[list[float], list[float]]:
    """n paired rounds: a host state shared by both phases of a round (drifting, with bursts),
    the sink's factor on top, and each phase's own noise."""
    rng = np.random.default_rng(seed)
    host = 280.0 * np.exp(rng.normal(0.0, 0.15, n))
    base = host * np.exp(rng.normal(0.0, noise, n))
    other = factor * host * np.exp(rng.normal(0.0, noise, n))
    return base.tolist(), other.tolist()


def test_many_rounds_of_a_cheap_sink_are_ok() -> None:
    base, other = _rounds(30, 1.02, 0.05, seed=1)
    point, lo, hi = bench.ratio_interval(base, other)
    assert lo < point < hi <= bench.TARGET_SINK_P99
    assert bench.verdict(point, lo, hi) == "ok"


def test_a_sink_that_costs_a_third_is_missed_whatever_the_noise() -> None:
    base, other = _rounds(30, 1.33, 0.05, seed=2)
    point, lo, hi = bench.ratio_interval(base, other)
    assert lo > bench.TARGET_SINK_P99
    assert bench.verdict(point, lo, hi) == "MISSED"


def test_few_noisy_rounds_decide_nothing_even_when_the_point_ratio_looks_fine() -> None:
    base, other = _rounds(4, 1.0, 0.35, seed=3)
    base[1] *= 2.5        # a burst of the host's in one round, as seen on the shared VM
    point, lo, hi = bench.ratio_interval(base, other)
    assert lo < bench.TARGET_SINK_P99 < hi
    assert bench.verdict(point, lo, hi).startswith("undecided")


def test_the_verdict_is_reproducible_and_one_round_is_judged_on_its_point() -> None:
    base, other = _rounds(12, 1.05, 0.1, seed=4)
    assert bench.ratio_interval(base, other) == bench.ratio_interval(base, other)
    assert bench.ratio_interval([300.0], [320.0]) == pytest.approx((320 / 300,) * 3)
    assert bench.verdict(*bench.ratio_interval([300.0], [320.0])) == "ok"
    assert bench.verdict(*bench.ratio_interval([300.0], [340.0])) == "MISSED"


def test_unpaired_rounds_are_refused_with_a_clear_error() -> None:
    with pytest.raises(ValueError, match="paired rounds"):
        bench.ratio_interval([300.0, 310.0], [320.0])
    with pytest.raises(ValueError, match="paired rounds"):
        bench.ratio_interval([], [])


def test_pooled_runs_of_one_code_narrow_the_interval_each_against_its_own_baseline() -> None:
    # Two runs of a sink costing 5 %, made while the host was in different states (the loop's
    # p99 ~190 µs in one, ~280 µs in the other).
    b1, o1 = _rounds(20, 1.05, 0.12, seed=9)
    b2, o2 = _rounds(20, 1.05, 0.12, seed=10)
    b1, o1 = [x * 0.68 for x in b1], [x * 0.68 for x in o1]
    one = [bench.ratio_interval(b, o) for b, o in ((b1, o1), (b2, o2))]
    point, lo, hi = bench.pooled_interval([(b1, o1), (b2, o2)])
    assert hi - lo < min(r[2] - r[1] for r in one)
    assert lo < 1.05 < hi
    # the pooled point is the runs' ratios' geometric mean, not a median across host states
    assert point == pytest.approx(float(np.sqrt(one[0][0] * one[1][0])))
    # one run pooled is that run's ratio and interval, exactly
    assert bench.pooled_interval([(b1, o1)]) == bench.ratio_interval(b1, o1)
    with pytest.raises(ValueError, match="paired rounds"):
        bench.pooled_interval([(b1, o1), ([300.0], [])])


def test_pool_reads_earlier_json_results_and_refuses_other_files(tmp_path: Path) -> None:
    def write(name: str, base: list[float], other: list[float]) -> Path:
        def res(label: str, p99: float) -> dict[str, object]:
            return {"label": label, "sensors": 4, "rate_hz": 1000, "window_s": 4.0,
                    "written": 4000, "received": 4000, "dropped": 0, "board_dropped_tx": 0,
                    "lat_med_us": 200.0, "lat_p99_us": 600.0, "base_med_us": 100.0,
                    "base_p99_us": 400.0, "added_med_us": 100.0, "read_med_us": 70.0,
                    "proc_med_us": 70.0, "inproc_med_us": 140.0, "inproc_p99_us": 400.0,
                    "cpu": 0.16, "loop_p50_us": 100.0, "loop_p99_us": p99}
        rounds = [r for b, o in zip(base, other, strict=True)
                  for r in (res("4x1000Hz", b), res("4x1000Hz+view", o))]
        path = tmp_path / name
        path.write_text(__import__("json").dumps({"medians": [], "rounds": rounds}))
        return path

    b1, o1 = _rounds(30, 1.02, 0.05, seed=7)
    b2, o2 = _rounds(30, 1.33, 0.05, seed=8)
    cheap, dear = write("a.json", b1, o1), write("b.json", b2, o2)
    report = bench.pool_files([cheap])
    assert report.splitlines()[-1].endswith(": ok")
    assert bench.main(["--pool", str(cheap)]) == 0
    assert bench.main(["--pool", str(dear)]) == 1       # the exit status says MISSED
    bad = tmp_path / "c.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"not a tools/bench_e2e\.py --json result"):
        bench.pool_files([bad])


def test_rounds_rotate_the_phases_with_or_without_a_view_phase() -> None:
    plain = [("4x1000Hz", ""), ("4x1000Hz+record", "record: ...")]
    assert [bench.round_order(plain, k)[0][0] for k in range(3)] == \
        ["4x1000Hz", "4x1000Hz+record", "4x1000Hz"]
    three = [("a", ""), ("b", ""), ("c", "")]
    assert bench.round_order(three, 2) == [("c", ""), ("a", ""), ("b", "")]
    # the control waits for the view's CPU share: the given order until one was measured
    assert bench.round_order(three, 2, hold=True) == three
