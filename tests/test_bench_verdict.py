"""The end-to-end benchmark's verdict on a sink's cost (``tools/bench_e2e.py``): a ratio of
the loop p99 with its bootstrap interval, and ok / MISSED / undecided from it. A user reads
this line to decide whether the rerun sink may stay on next to the controller."""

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
