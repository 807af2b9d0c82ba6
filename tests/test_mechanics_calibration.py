"""The calibration objective's terms (planner.calibration, docs/calibration.md): the capped
cell cost, the peak-force trend of Fig. 4 and the lambda_FTL range of Sec. V-A."""

from __future__ import annotations

import math

import pytest

from planner import calibration as cal


def _row(paper, model):
    return {"paper": paper, "model_mN": model}


def test_numeric_cell_cost_is_the_squared_log_ratio_in_units_of_1_25():
    # (ln((model + 2) / (paper + 2)) / ln 1.25)^2: a miss by a factor 1.25 (offset 2 mN)
    cell = {"mean_mN": 98.0, "sd_mN": 10.0}
    assert cal.cell_cost(_row(cell, 1.25 * 100.0 - 2.0)) == pytest.approx(1.0, rel=1e-12)
    assert cal.cell_cost(_row(cell, 98.0)) == 0.0


def test_cell_cost_is_capped_at_a_factor_3():
    # the S-Sharp tendon-only bottom cells (model NT vs 129-249 mN) cost ~350 each uncapped
    cell = {"mean_mN": 249.0, "sd_mN": 24.0}
    cap = (math.log(cal.CELL_COST_CAP) / math.log(1.25)) ** 2
    assert cal.cell_cost(_row(cell, 0.0)) == pytest.approx(cap, rel=1e-12)
    assert cal.cell_cost(_row("NT", 1e4)) == pytest.approx(cap, rel=1e-12)
    assert cal.cell_cost(_row("NT", 20.0)) == pytest.approx(1.0, rel=1e-12)


def test_trend_cost_counts_each_fjm_peak_at_or_above_the_tendon_only_peak():
    # Fig. 4 caption: FJM-assisted forces below tendon-only in all scenarios
    pk = {"Tendon": 0.2, "ES1": 0.1, "ES2": 0.25, "ES3": 0.2, "ES4": 0.19}
    got = cal.trend_cost({cal.PEAK_KEY: pk})
    want = (math.log(0.25 / 0.2) / math.log(1.25)) ** 2 + 0.0   # ES3 equal: log 1 = 0
    assert got == pytest.approx(want, rel=1e-12)
    assert cal.trend_cost({cal.PEAK_KEY: {"Tendon": 0.2, "ES1": 0.1, "ES2": 0.1,
                                          "ES3": 0.1, "ES4": 0.1}}) == 0.0


def test_lambda_cost_is_zero_inside_the_papers_range_and_quadratic_outside():
    # Sec. V-A: lambda_FTL "ranges from 0.09 to 0.2 after 4 segments extension"
    assert cal.lambda_cost({"a": 0.09, "b": 0.15, "c": 0.2}) == 0.0
    assert cal.lambda_cost({"a": 0.24}) == pytest.approx(4.0, rel=1e-9)
    assert cal.lambda_cost({"a": 0.07, "b": float("nan")}) == pytest.approx(1.0, rel=1e-9)
