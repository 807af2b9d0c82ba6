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


# ------------------------------------------------------------ rig sensitivity study
# docs/rig-sensitivity.md, `jsnake calibrate --sensitivity`: the rig unknowns are varied in
# memory on copies of the given scenarios; the bundled problem files are never touched.

def _scenarios():
    return {sc.name: sc for sc in cal.load_scenarios()}


def test_scenario_variant_moves_only_the_named_ring_and_leaves_the_file_alone():
    import hashlib
    sc = _scenarios()["S-Sharp"]
    src = cal.resolve_problem("problems/s_sharp.toml")
    before = hashlib.sha256(src.read_bytes()).hexdigest()
    var = cal.scenario_variant(sc, {"bottom": 30.0})
    assert hashlib.sha256(src.read_bytes()).hexdigest() == before
    s0, s1 = cal.ring_s_mm(sc), cal.ring_s_mm(var)
    assert s0["bottom"] == pytest.approx(15.0, abs=1e-9)
    assert s1["bottom"] == pytest.approx(30.0, abs=1e-9)
    assert s1["middle"] == pytest.approx(s0["middle"], abs=1e-12)
    assert s1["top"] == pytest.approx(s0["top"], abs=1e-12)
    # the ring's centre is on the centreline at its new arc length (30 mm is 7.5 mm into
    # the first arc, past the 22.515 mm lead-in): it left the entry axis x = 0
    cp = {c.name: c for c in var.problem.checkpoints}["bottom"]
    assert abs(cp.position[0]) > 1e-4
    with pytest.raises(cal.BadInputError, match="no checkpoint named"):
        cal.scenario_variant(sc, {"nowhere": 10.0})


def test_bottom_ring_moved_into_the_s_bend_is_touched_by_the_tendon_only_body():
    # docs/calibration.md: at s = 15 mm (the distal pole of the first segment, which pivots
    # about the entry) the S-Sharp tendon-only body never touches the bottom ring (Table II:
    # 129-249 mN).  Inside the first arc the soft body presses it (the study's claim).
    from planner.mechanics import load_params, simulate
    sc = _scenarios()["S-Sharp"]
    params = load_params()
    got = {}
    for s in (15.0, 30.0):
        var = cal.scenario_variant(sc, {"bottom": s})
        pred = simulate(var.problem, var.bends, var.directions, mode="tdcr", strategy=None,
                        params=params, record_rects=False)
        assert pred.status == "ok"
        got[s] = [pred.forces["bottom"][ph] for ph in cal.PHASES]
    assert got[15.0] == [0.0, 0.0, 0.0]
    assert min(got[30.0]) > 0.05   # N: every phase touches, far above the 5 mN floor


def test_sensitivity_counts_and_decided_cells():
    sd = {"mean_mN": 100.0, "sd_mN": 10.0}
    rows_a = [{"scenario": "X", "checkpoint": "middle", "phase": "phase2", "column": "Tendon",
               "paper": sd, "model_mN": 95.0, "within_sd": True, "ratio": 0.95},
              {"scenario": "X", "checkpoint": "top", "phase": "phase3", "column": "ES1",
               "paper": "NT", "model_mN": 0.0, "within_sd": True, "ratio": None}]
    rows_b = [dict(rows_a[0], model_mN=140.0, within_sd=False, ratio=1.4),
              dict(rows_a[1], model_mN=30.0, within_sd=False)]
    assert cal._count(rows_a) == {"n_num": 1, "sd": 1, "x15": 1, "n_nt": 1, "nt": 1,
                                  "n_num_t": 1, "sd_t": 1, "x15_t": 1}
    assert cal._count(rows_b) == {"n_num": 1, "sd": 0, "x15": 1, "n_nt": 1, "nt": 0,
                                  "n_num_t": 1, "sd_t": 0, "x15_t": 1}
    # a miss beyond a factor 1.5 counts in neither
    rows_c = [dict(rows_a[0], model_mN=151.0, within_sd=False, ratio=1.51)]
    assert cal._count(rows_c)["x15"] == 0 and cal._count(rows_c)["x15_t"] == 0
    dec = cal._decides([{"rows": rows_a}, {"rows": rows_b}])
    assert dec == ["X middle 2 Tendon (95 .. 140 mN)", "X top 3 ES1 (NT .. 30 mN)"]
    assert cal._decides([{"rows": rows_a}, {"rows": rows_a}]) == []


def test_calibrate_sensitivity_and_report_only_are_exclusive(capsys, tmp_path):
    from planner.cli import main
    out = tmp_path / "s.md"
    rc = main(["calibrate", "--sensitivity", "--report-only", "--sensitivity-report",
               str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "exclusive" in err and "Traceback" not in err
    assert not out.exists()


def test_sensitivity_study_zero_offset_reproduces_the_shipped_cells():
    # a ring moved by 0 mm is the problem rebuilt in memory (problem_from_dict): the same
    # cells as the shipped problem file, and the rendered report has its table
    from planner.mechanics import load_params
    params = load_params()
    unk = cal.Unknown("middle_ring", "middle ring offset (mm)", (0.0,), "ring", ring="middle")
    study = cal.sensitivity_study(params, cal.load_scenarios(), unknowns=(unk,))
    assert [r["key"] for r in study] == ["shipped", "middle_ring"]
    shipped, moved = study
    assert moved["counts"] == shipped["counts"] and shipped["counts"]["n_num"] == 20
    assert [r["model_mN"] for r in moved["rows"]] == [r["model_mN"] for r in shipped["rows"]]
    md = cal.render_sensitivity(study, params, unknowns=(unk,))
    assert "## middle ring offset (mm)" in md and "Shipped model:" in md
    assert "Cells whose verdict changes over this range: none." in md
