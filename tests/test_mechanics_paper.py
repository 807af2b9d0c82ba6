"""The paper's trends in the calibrated model (Table II and Sec. V-B of the paper).

These use the packaged, calibrated parameters and the paper channel problem files.
Numbers quoted from Table II ("Summary of force measurements") are cited at the use.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest

from planner.mechanics import load_params, simulate
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("Tendon", "ES1", "ES2", "ES3", "ES4")


@functools.cache
def tables(name: str) -> dict:
    prob = load_problem(ROOT / "problems" / f"{name}.toml")
    sb = np.asarray(prob.reference_bends(), float)
    b, d = np.abs(sb), np.where(sb >= 0, 0.0, math.pi)
    params = load_params()
    out = {}
    for col in COLUMNS:
        mode = "tdcr" if col == "Tendon" else "fjm"
        pred = simulate(prob, b, d, mode=mode, strategy=None if mode == "tdcr" else col,
                        params=params, record_rects=False)
        assert pred.status == "ok", (name, col, pred.diagnostics)
        out[col] = pred.forces
    return out


def _max_cell(table) -> float:
    return max((v for row in table.values() for v in row.values() if v is not None),
               default=0.0)


@pytest.mark.parametrize("scenario,checkpoint,phase", [
    # Table II: C-Gentle middle, phase II: Tendon 90 +- 16, ES1..ES4 33..35 mN
    ("c_gentle", "middle", "phase2"),
    # Table II: S-Sharp middle, phase II: Tendon 418 +- 40, ES1..ES4 103..111 mN
    ("s_sharp", "middle", "phase2"),
    # Table II: S-Sharp middle, phase III: Tendon 340 +- 49, ES1..ES4 52..63 mN: a known
    # miss of the fit (M3.1: tendon-only NT, ES 35-37 mN; M3: 29 / 43-52; docs/calibration.md)
    pytest.param("s_sharp", "middle", "phase3", marks=pytest.mark.xfail(
        strict=True, reason="M3.1 fit: S-Sharp tendon-only middle III NT (Table II 340)")),
])
def test_fjm_assisted_below_tendon_only_where_table2_has_both(scenario, checkpoint, phase):
    t = tables(scenario)
    tendon = t["Tendon"][checkpoint][phase]
    for es in COLUMNS[1:]:
        assert t[es][checkpoint][phase] < tendon


def test_fjm_assisted_highest_cell_below_tendon_only_on_the_given_rows():
    # Sec. V-B: "our prototype exerts significantly less force on the surroundings than a
    # standard TDCR"; Table II rows C-Gentle and S-Sharp
    for scenario in ("c_gentle", "s_sharp"):
        t = tables(scenario)
        assert max(_max_cell(t[es]) for es in COLUMNS[1:]) < _max_cell(t["Tendon"])


@functools.cache
def peaks(name: str) -> dict:
    prob = load_problem(ROOT / "problems" / f"{name}.toml")
    sb = np.asarray(prob.reference_bends(), float)
    b, d = np.abs(sb), np.where(sb >= 0, 0.0, math.pi)
    out = {}
    for col in COLUMNS:
        mode = "tdcr" if col == "Tendon" else "fjm"
        pred = simulate(prob, b, d, mode=mode, strategy=None if mode == "tdcr" else col,
                        params=load_params(), record_rects=False)
        out[col] = pred.metrics["peak_wall_force_n"]
    return out


def test_fjm_assisted_peak_wall_force_below_tendon_only_c_gentle():
    # Fig. 4 caption: "significantly lower forces exerted by FJM-assisted operations across
    # all scenarios"; the optimiser minimises the peak wall force, so the trend must hold
    # for it too.  Regression: M2 had C-Gentle FJM 128 mN vs tendon-only 89 mN
    pk = peaks("c_gentle")
    assert max(pk[es] for es in COLUMNS[1:]) < pk["Tendon"]


def test_fjm_assisted_peak_wall_force_below_tendon_only_s_sharp():
    # Fig. 4 caption, as above.  Regression: the M3 model had S-Sharp FJM 1026-1082 mN vs
    # tendon-only 1075 mN, partly from states recorded at a never-solved sample assignment
    # (tests/test_mechanics_regressions.py); M3.1 (refit, 6 sub-steps): 633-717 vs 895 mN
    pk = peaks("s_sharp")
    assert max(pk[es] for es in COLUMNS[1:]) < pk["Tendon"]


@pytest.mark.parametrize("es", [
    pytest.param("ES1", marks=pytest.mark.xfail(
        strict=True, reason="M3.1 fit: C-Gentle middle II ES1 23 mN (Table II 34 +- 6)")),
    "ES2", "ES3",
    pytest.param("ES4", marks=pytest.mark.xfail(
        strict=True, reason="M3.1 fit: C-Gentle middle II ES4 23 mN (Table II 33 +- 9)"))])
def test_c_gentle_middle_phase2_fjm_within_one_sd_of_table2(es):
    # Table II, C-Gentle middle checkpoint, phase II, FJM-assisted: ES1 34 +- 6, ES2 33 +- 10,
    # ES3 35 +- 11, ES4 33 +- 9 mN (M3.1 fit: 23-25 mN; M3: 29-30 mN; M2: 23 mN)
    paper = {"ES1": (34, 6), "ES2": (33, 10), "ES3": (35, 11), "ES4": (33, 9)}[es]
    v = 1e3 * tables("c_gentle")[es]["middle"]["phase2"]
    assert abs(v - paper[0]) <= paper[1], v


@pytest.mark.xfail(strict=True, reason="M3.1 fit: S-Sharp middle III ES2 / ES3 37 mN "
                   "(Table II 63 +- 15 / 55 +- 13); the M3 fit's 52 mN came with states "
                   "recorded at a never-solved sample assignment")
@pytest.mark.parametrize("es,mean,sd", [("ES2", 63, 15), ("ES3", 55, 13)])
def test_s_sharp_middle_phase3_within_one_sd_of_table2(es, mean, sd):
    # Table II, S-Sharp middle checkpoint, phase III: ES2 63 +- 15, ES3 55 +- 13 mN
    v = 1e3 * tables("s_sharp")[es]["middle"]["phase3"]
    assert abs(v - mean) <= sd, v


def test_sharp_above_gentle_and_s_above_c_tendon_only():
    # Sec. V-B: sharp bending is "an extreme scenario to quantify the maximum force";
    # Table II: the S-Sharp tendon-only forces (up to 418 mN) exceed C-Gentle's (90 mN).
    # M3 missed it (S-Sharp 219 / 29 / 235 mN vs C-Gentle 201 / 290 / 234); M3.1 (refit
    # after the sample-assignment fixes): largest cell 231 vs 177 mN
    peak = {n: _max_cell(tables(n)["Tendon"]) for n in ("c_gentle", "s_sharp")}
    assert peak["s_sharp"] > peak["c_gentle"]


def test_sharp_above_gentle_and_s_above_c_fjm():
    # Table II: S-Sharp FJM-assisted middle ring, phase II 103..111 mN > C-Gentle 33..35 mN
    # (the cells where the paper has numbers for both)
    for es in COLUMNS[1:]:
        s_sharp = tables("s_sharp")[es]["middle"]["phase2"]
        c_gentle = tables("c_gentle")[es]["middle"]["phase2"]
        assert s_sharp > c_gentle > 0, es


def test_table2_dashes_reproduced():
    # Table II: "--" (no segment passed) at middle/top in phase I and top in phase II
    for scenario in ("c_gentle", "s_sharp"):
        for col, t in tables(scenario).items():
            assert t["middle"]["phase1"] is None, (scenario, col)
            assert t["top"]["phase1"] is None and t["top"]["phase2"] is None, (scenario, col)
            assert t["bottom"]["phase1"] is not None
            assert t["middle"]["phase2"] is not None and t["top"]["phase3"] is not None


def test_bottom_checkpoint_no_touch_for_fjm_as_in_table2():
    # Table II: C-Gentle and S-Sharp bottom checkpoint, FJM-assisted: NT in every phase
    for scenario in ("c_gentle", "s_sharp"):
        for es in COLUMNS[1:]:
            assert all(v == 0.0 for v in tables(scenario)[es]["bottom"].values())


def test_es_spread_s_sharp_was_32_to_128_pct_now_a_few_pct():
    # regression: with a side-dependent FJM friction the S-Sharp middle cells spread
    # (max - min) / mean = 0.32 (phase II) and 1.23 (phase III) over ES1..ES4 (M's fit);
    # Table II: 103..111 mN (0.07) and 52..63 mN (0.19), "the forwarding order of FJMs has
    # only a minor impact" (Sec. V-B).  Phase II within 10 %; phase III within 0.25: Table
    # II's means spread (63 - 52) / 57.75 = 0.19 there with sds of 4-16 mN (M3: 43-52 mN,
    # 0.19; the couples of the FJM channels' levers make ES1/ES4 differ from ES2/ES3).
    t = tables("s_sharp")
    for phase, limit in (("phase2", 0.10), ("phase3", 0.25)):
        v = [t[es]["middle"][phase] for es in COLUMNS[1:]]
        assert min(v) > 0
        assert (max(v) - min(v)) / np.mean(v) < limit, (phase, v)
