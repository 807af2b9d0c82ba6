"""Tests of planner.metrics: Table II aggregation, lambda_FTL, shape deviation, tip error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from planner import metrics


@dataclass
class Rec:
    phase: int
    duration: float
    ring_force: np.ndarray
    passing: np.ndarray


def _rec(phase, dur, forces, passing):
    return Rec(phase, dur, np.array([forces], float), np.array([passing], bool))


def test_force_table_is_max_over_segments_of_time_weighted_mean():
    # segment 0 passes in phase 2 with 0.1 N for 1 s and 0.4 N for 3 s -> mean 0.325 N;
    # segment 1 passes with 0.3 N for 2 s -> 0.3 N; the table cell is the max, 0.325 N.
    recs = [_rec(2, 1.0, [0.1, 0.0], [True, False]),
            _rec(2, 3.0, [0.4, 0.3], [True, True]),
            _rec(2, 2.0, [9.0, 0.3], [False, True])]
    t = metrics.force_table(["middle"], recs, nt_threshold=1e-3)
    assert t["middle"]["phase2"] == pytest.approx(0.325, abs=1e-12)
    assert t["middle"]["phase1"] is None      # no segment passed in phase 1
    assert t["middle"]["phase3"] is None


def test_force_table_no_touch_is_zero_not_none():
    recs = [_rec(1, 1.0, [0.0004, 0.0], [True, True])]
    t = metrics.force_table(["bottom"], recs, nt_threshold=1e-3)
    assert t["bottom"]["phase1"] == 0.0
    assert metrics.table_to_mn(t)["bottom"] == {"phase1": 0.0, "phase2": None,
                                                 "phase3": None}


def test_render_table_shows_nt_and_dashes():
    t = {"bottom": {"phase1": 0.0, "phase2": 0.129, "phase3": None}}
    txt = metrics.render_table({"Tendon": t})
    line = [ln for ln in txt.splitlines() if ln.startswith("bottom")][0]
    assert "NT" in line and "129" in line and "--" in line


def test_lambda_ftl_zero_for_a_body_that_does_not_move():
    r = np.array([[0.0, 0.0, 0.0, 0.03]])
    assert metrics.lambda_ftl([r, r, r], width=0.015, res=2.5e-4) == 0.0


def test_lambda_ftl_of_a_sideways_shift_is_the_uncovered_strip():
    # a 30 mm x 15 mm body shifted sideways by 1.5 mm: white = 30 x 1.5, grey = 30 x 15
    a = np.array([[0.0, 0.0, 0.0, 0.03]])
    b = np.array([[0.0, 0.0015, 0.0, 0.03]])
    lam = metrics.lambda_ftl([a, b], width=0.015, res=1e-4)
    assert lam == pytest.approx(0.1, abs=0.01)


def test_lambda_ftl_perfect_extension_along_a_line_is_zero():
    # a body growing along its own axis sweeps only area it now occupies
    seq = [np.array([[0.0, 0.0, 0.0, 0.015 * k]]) for k in range(1, 5)]
    assert metrics.lambda_ftl(seq, width=0.015, res=2.5e-4) == pytest.approx(0.0, abs=1e-3)


def test_shape_deviation_and_tip_error():
    planned = np.array([[0, 0], [0, 0.09], [0, 0.18]], float)
    actual = planned + np.array([[0, 0], [0.0018, 0], [0.0036, 0]])
    assert metrics.shape_deviation_pct(actual, planned, 0.18) == pytest.approx(2.0)
    assert metrics.tip_error(actual[-1], planned[-1]) == pytest.approx(0.0036)
