"""The bend NLP: its results are checked independently of the solver (kinematics FK,
geometry clearance, limits, equal bends per cycle, tip at the goal) on every shipped
problem; failures are reported, never hidden; the CasADi chain equals the numpy FK."""

from __future__ import annotations

import dataclasses
import glob
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import geometry
from planner import kinematics as kin
from planner import optimize as O
from planner.errors import BadInputError, SolveFailedError
from planner.problem import Goal, load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = sorted(glob.glob(str(ROOT / "problems" / "*.toml")))
DEG = math.pi / 180
_CACHE: dict = {}


def problem(name):
    key = ("p", name)
    if key not in _CACHE:
        _CACHE[key] = load_problem(ROOT / "problems" / f"{name}.toml")
    return _CACHE[key]


def optimised(name):
    key = ("r", name)
    if key not in _CACHE:
        _CACHE[key] = O.optimize(problem(name), simulate=False)
    return _CACHE[key]


def independent_check(prob, res):
    """Recompute everything from the result's bends with kinematics + geometry."""
    spec = prob.robot
    th, g = np.asarray(res.bends), np.asarray(res.directions)
    n = th.size
    if prob.dim == 2:
        signed = np.where(np.abs(np.cos(g) + 1) < 1e-9, -th, th)
        d = prob.entry.direction
        fk = kin.planar_forward_kinematics(spec, signed, entry_xy=prob.entry.position[:2],
                                           entry_heading=math.atan2(d[1], d[0]))
    else:
        fk = kin.forward_kinematics(spec, th, g, entry_position=prob.entry.position,
                                    entry_rotation=prob.entry.rotation)
    clr = geometry.segment_clearance(prob, fk.poles[:, 0], fk.poles[:, 1], spec.radius)
    assert np.min(clr) >= prob.margin - 1e-6, f"clearance {np.min(clr) * 1e3:.3f} mm"
    assert np.max(th) <= prob.bend_limit + 1e-9
    assert np.linalg.norm(fk.tip - prob.goal.position) <= prob.goal.tolerance + 1e-9
    assert sum(c.segments for c in res.cycles) == n
    j = 0
    for c in res.cycles:
        want = kin.to_bend_vector(c.bend, c.direction)
        got = kin.to_bend_vector(th[j:j + c.segments], g[j:j + c.segments])
        assert np.allclose(got, want, atol=1e-9), "cycle joints must share one bend"
        assert c.bend <= prob.bend_limit + 1e-9
        j += c.segments
    assert np.allclose(res.points, fk.points, atol=1e-9)
    return fk, clr


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: Path(p).stem)
def test_optimised_plan_respects_every_constraint(path):
    name = Path(path).stem
    res = optimised(name)
    assert res.status == "optimal"
    assert res.solver["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    independent_check(problem(name), res)
    if res.mode == "fjm":
        assert all(sorted(c.fjm_order) == [1, 2, 3, 4] for c in res.cycles)


def test_search_warm_start_gives_a_valid_plan():
    """Real OMPL search (seed 0) as the warm start, then the NLP."""
    from planner.search import find_path
    prob = problem("c_gentle")
    sr = find_path(prob, seed=0, time_limit=10.0)
    assert sr.status == "exact"
    res = O.optimize(prob, sr, simulate=False)
    independent_check(prob, res)


def test_gentle_mode_keeps_10_degrees():
    res = optimised("c_gentle")
    assert np.max(res.bends) <= 10 * DEG + 1e-9


def test_failed_solve_reports_status_and_last_iterate():
    prob = problem("c_gentle")
    far = dataclasses.replace(prob, goal=Goal(position=prob.goal.position + [0.08, 0.0, 0.0],
                                              tolerance=0.001))
    with pytest.raises(SolveFailedError) as e:
        O.optimize(far, simulate=False, force_model=O.ClearanceForceModel(),
                   partitions="single")
    d = e.value.diagnostics
    assert d["status"] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert len(d["last_iterate_bends_deg"]) == len(prob.reference_bends())
    assert d["violations"], "a failed solve names the violated constraints"
    res = O.optimize(far, simulate=False, force_model=O.ClearanceForceModel(),
                     partitions="single", raise_on_failure=False)
    assert res.status == "failed" and res.cycles == []


def test_solvers_chosen_by_name_agree():
    prob = problem("c_gentle")
    ref = prob.reference_bends()
    out = {}
    for solver in ("ipopt", "feasiblesqpmethod"):
        nlp = O.ChainNLP(prob, len(ref), solver=solver, force_model=O.ClearanceForceModel())
        rec = nlp.solve((1,) * len(ref), "ES1", ref)
        assert rec.success, (solver, rec.status)
        out[solver] = (nlp.bends_of(rec.x), rec.objective)
    assert np.allclose(out["ipopt"][0], out["feasiblesqpmethod"][0], atol=1e-4)
    assert out["ipopt"][1] == pytest.approx(out["feasiblesqpmethod"][1], rel=1e-5)


def test_unknown_solver_is_bad_input():
    with pytest.raises(BadInputError, match="solver"):
        O.ChainNLP(problem("c_gentle"), 12, solver="nosuchsolver",
                   force_model=O.ClearanceForceModel())


# --------------------------------------------------------------------------- the chain
@pytest.fixture(scope="module")
def nlp2d():
    prob = problem("s_sharp")
    return prob, O.ChainNLP(prob, 12, force_model=O.ClearanceForceModel())


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-15 * DEG, 15 * DEG), min_size=12, max_size=12))
def test_casadi_chain_equals_planar_fk(nlp2d, kappa):
    prob, nlp = nlp2d
    samples = nlp.samples_of(nlp.initial_x(np.array(kappa)))
    d = prob.entry.direction
    fk = kin.planar_forward_kinematics(prob.robot, np.array(kappa),
                                       entry_xy=prob.entry.position[:2],
                                       entry_heading=math.atan2(d[1], d[0]))
    prox, dist = fk.poles[:, 0], fk.poles[:, 1]
    want = np.concatenate([prox + t * (dist - prox) for t in O.SAMPLE_T], axis=1)
    assert np.allclose(samples.reshape(12, len(O.SAMPLE_T), 3), want.reshape(12, -1, 3),
                       atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 15 * DEG), st.floats(0, 2 * math.pi)),
                min_size=6, max_size=6))
def test_casadi_chain_equals_3d_fk(nlp3d, bends):
    prob, nlp = nlp3d
    th = np.array([b[0] for b in bends])
    g = np.array([b[1] for b in bends])
    samples = nlp.samples_of(nlp.initial_x(kin.to_bend_vector(th, g)))
    fk = kin.forward_kinematics(prob.robot, th, g, entry_position=prob.entry.position,
                                entry_rotation=prob.entry.rotation)
    prox, dist = fk.poles[:, 0], fk.poles[:, 1]
    want = np.stack([prox + t * (dist - prox) for t in O.SAMPLE_T], axis=1)
    assert np.allclose(samples.reshape(6, len(O.SAMPLE_T), 3), want, atol=1e-12)


@pytest.fixture(scope="module")
def nlp3d():
    prob = problem("borescope_3d")
    return prob, O.ChainNLP(prob, 6, force_model=O.ClearanceForceModel())


# --------------------------------------------------------------------------- partitions
def test_all_partitions_counts_compositions():
    assert len(O.all_partitions(6, 6)) == 2 ** 5
    assert len(O.all_partitions(6, 2)) == 13      # Fibonacci F(7)
    assert all(sum(p) == 7 and max(p) <= 3 for p in O.all_partitions(7, 3))


def test_dp_partition_recovers_equal_bend_blocks():
    b = np.array([0, 0, 10, 10, 10, 10, -10, -10, 0], float) * DEG
    assert O.dp_partition(b, 4, 1e-6) == (2, 4, 2, 1)
    # cycles capped at 3 slots: the 4-block splits
    assert max(O.dp_partition(b, 3, 1e-6)) <= 3
    # a high price per cycle merges blocks even when the bends differ
    assert len(O.dp_partition(b, 9, 10.0)) == 1


def test_strategy_order_is_cyclic():
    assert O.strategy_order("ES1") == (1, 2, 3, 4)
    assert O.strategy_order("es3") == (3, 4, 1, 2)
    with pytest.raises(BadInputError):
        O.strategy_order("ES5")


# --------------------------------------------------------------------------- plan files / CLI
def _plan_cli(tmp_path, *extra):
    from planner import cli
    out = tmp_path / "plan.json"
    code = cli.main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out), *extra])
    return code, out


def test_plan_file_round_trips(tmp_path):
    from hw.commands import schedule_from_json, schedule_to_json
    from planner.planfile import read_plan, write_plan

    code, out = _plan_cli(tmp_path, "--strategy", "ES2")
    assert code == 0
    plan = read_plan(out)
    for key in ("cycles", "predicted", "schedule", "execution"):
        assert key in plan
    assert plan["predicted"]["mode"] == "fjm" and plan["strategy"] == "ES2"
    # both modes' forces of the same path, in the DESIGN.md shape
    tdcr = plan["predicted"]["tendon_only"]
    assert tdcr["mode"] == "tdcr" and set(tdcr["forces_mN"]) == set(
        plan["predicted"]["forces_mN"])
    cmp_ = plan["predicted"]["compare"]
    assert cmp_["fjm_peak_mN"] == pytest.approx(
        1e3 * plan["predicted"]["metrics"]["peak_wall_force_n"])
    assert cmp_["tendon_only_peak_mN"] == pytest.approx(
        1e3 * tdcr["metrics"]["peak_wall_force_n"])
    assert plan["solver"]["optimize"]["result"] == "optimal"
    assert plan["path"]["source"] == "optimize"
    assert all(c["fjm_order"] == [2, 3, 4, 1] for c in plan["cycles"])
    joints = plan["path"]["joints"]
    assert sum(c["segments"] for c in plan["cycles"]) == len(joints)
    j = 0
    for c in plan["cycles"]:
        for k in range(c["segments"]):
            assert joints[j + k]["bend_deg"] == pytest.approx(c["bend_deg"], abs=1e-6)
        j += c["segments"]
    sched = schedule_from_json(plan)
    assert schedule_to_json(sched) == plan["schedule"]
    out2 = tmp_path / "again.json"
    write_plan(out2, plan)
    assert read_plan(out2) == plan


def test_plan_tendon_only_mode_has_no_fjm_commands(tmp_path):
    from planner.planfile import read_plan

    code, out = _plan_cli(tmp_path, "--mode", "tdcr", "--partitions", "single")
    assert code == 0
    plan = read_plan(out)
    assert plan["predicted"]["mode"] == "tdcr" and plan["mode"] == "tdcr"
    fjm = plan["predicted"]["fjm"]                 # the FJM-assisted prediction too
    assert fjm["mode"] == "fjm" and fjm["strategy"] == "ES1"
    assert set(fjm["forces_mN"]) == set(plan["predicted"]["forces_mN"])
    assert plan["predicted"]["compare"]["tendon_only_peak_mN"] == pytest.approx(
        1e3 * plan["predicted"]["metrics"]["peak_wall_force_n"])
    assert not any(c["op"] in ("jam", "release", "fjm_extend") for c in plan["schedule"])
    assert all(c["fjm_order"] == [] for c in plan["cycles"])


def test_plan_rejects_a_bad_strategy_with_exit_2(tmp_path):
    code, out = _plan_cli(tmp_path, "--strategy", "ES9")
    assert code == 2 and not out.exists()


def test_plan_file_validation_names_the_field(tmp_path):
    import json

    from planner.errors import PlanFileError
    from planner.planfile import read_plan

    code, out = _plan_cli(tmp_path, "--strategy", "ES1", "--partitions", "single")
    assert code == 0
    plan = json.loads(out.read_text())
    bad = json.loads(json.dumps(plan))
    bad["cycles"][0]["bend_deg"] = 20.0
    (tmp_path / "b1.json").write_text(json.dumps(bad))
    with pytest.raises(PlanFileError, match=r"cycles\[0\]\.bend_deg"):
        read_plan(tmp_path / "b1.json")
    bad = json.loads(json.dumps(plan))
    bad["schedule"][1]["op"] = "explode"
    (tmp_path / "b2.json").write_text(json.dumps(bad))
    with pytest.raises(PlanFileError, match=r"schedule\[1\]"):
        read_plan(tmp_path / "b2.json")


# --------------------------------------------------------------------------- force vs naive
@pytest.mark.parametrize("name", ["s_sharp", "c_sharp"])
def test_optimised_peak_force_not_above_the_naive_plan(name):
    """The mechanics model's simulation (not the NLP's own model) of the chosen plan
    against the naive plan (centre line, one segment per cycle, ES1).  The naive plan
    competes in the discrete choice, so the chosen plan's score is never worse; its
    peak must not be either."""
    prob = problem(name)
    th, g, cyc, _ = O.naive_plan(prob)
    naive = O.predict(prob, th, g, cyc, mode="fjm", strategy="ES1", record_rects=False)
    res = O.choose_by_simulation(prob, optimised(name))
    assert res.predicted is not None and naive is not None
    independent_check(prob, res)
    assert res.solver["chosen_source"] in ("nlp", "reference", "sampled")
    assert (res.predicted.metrics["peak_wall_force_n"]
            <= naive.metrics["peak_wall_force_n"] + 1e-9)


def test_regression_rejected_first_step_returned_the_projected_start():
    """Bug: on spiral_sharp (search seed 0) the partition (1, 4, 4, 3), screened from the
    (1, 3, 3, 3, 2) solution, came back as Solve_Succeeded with the tip 3.243 mm from
    the goal (tolerance 2 mm) and segment 7 at -1.165 mm clearance: the trust-region
    loop rejected its first step and returned the start, the previous solution merely
    projected onto the coarser partition.  A successful solve must be feasible."""
    from planner.search import find_path

    prob = problem("spiral_sharp")
    sr = find_path(prob, seed=0)
    wb = O.warm_bends_from_search(prob, sr)
    nlp = O.ChainNLP(prob, len(wb), near_bends=wb)
    fpar = nlp.force_model.values(wb, (1,) * len(wb), "ES1")
    prev = nlp.solve((1, 3, 3, 3, 2), "ES1", wb, max_outer=1, fparams=fpar)
    assert prev.success
    for part in [(1, 4, 4, 3), (4, 4, 4), (2, 4, 4, 2)]:
        rec = nlp.solve(part, "ES1", x0=prev.x, max_outer=1, fparams=fpar)
        if rec.success:
            check = O.verify_plan(prob, nlp.project(nlp.bends_of(rec.x), part))
            assert check["violations"] == [], (part, check["violations"])
            assert check["tip_error_m"] <= prob.goal.tolerance


def test_partition_neighbours_are_one_move_away():
    got = set(O.partition_neighbours((2, 2), 4))
    assert got == {(4,), (1, 1, 2), (2, 1, 1), (1, 3), (3, 1)}
    assert all(sum(q) == 4 and max(q) <= 3 for q in O.partition_neighbours((2, 2), 3))


def test_regression_plan_failing_the_independent_check_is_never_returned():
    """Bug: an optimised plan that failed the independent check (spiral_sharp, segment 7
    clearance -1.17 mm) could be passed on as the plan.  Here the NLP is built for the
    problem's 0.5 mm margin and its plans are checked against a 2.6 mm margin, more
    than the 2.5 mm a 15 mm body can keep from both walls of c_gentle's 20 mm channel:
    every solved candidate must be rejected with its violation named, the result must
    carry no cycles (it cannot be scheduled or written), and the search path fails the
    same check (so no alternative exists either)."""
    from planner.search import find_path

    prob = problem("c_gentle")
    sr = find_path(prob, seed=0)
    wb = O.warm_bends_from_search(prob, sr)
    nlp = O.ChainNLP(prob, len(wb), near_bends=wb)
    tight = dataclasses.replace(prob, margin=2.6e-3)
    res = O.optimize(tight, sr, nlp=nlp, simulate=False, raise_on_failure=False,
                     strategy="ES1")
    assert res.status == "verification_failed" and res.cycles == []
    rej = res.solver["verification"]["rejected"]
    assert rej and len(rej) == res.solver["verification"]["checked"]
    for r in rej:
        assert any("< margin 2.600 mm" in v for v in r["violations"]), r
        assert r["min_clearance_mm"] < 2.6
    with pytest.raises(SolveFailedError) as e:
        O.optimize(tight, sr, nlp=nlp, simulate=False, strategy="ES1")
    assert e.value.diagnostics["status"] == "verification_failed"
    with pytest.raises(SolveFailedError, match="search path of c_gentle failed"):
        O.search_path_result(tight, sr)


def test_tighter_margin_gives_a_verified_plan_or_an_explicit_failure():
    """Margin just below the search path's clearance: the result is either the best
    candidate that passes the check (clearance >= margin, rejected ones listed with
    violations) or "verification_failed"; the verified search path is the alternative."""
    from planner.search import find_path

    prob = problem("c_gentle")
    sr = find_path(prob, seed=0)
    wb = O.warm_bends_from_search(prob, sr)
    clr = O.verify_plan(prob, wb)["min_clearance_m"]
    nlp = O.ChainNLP(prob, len(wb), near_bends=wb)
    tight = dataclasses.replace(prob, margin=clr - 1e-5)
    res = O.optimize(tight, sr, nlp=nlp, simulate=False, raise_on_failure=False,
                     strategy="ES1")
    rej = res.solver["verification"]["rejected"]
    assert all(r["violations"] and r["min_clearance_mm"] < 1e3 * tight.margin + 0.02
               for r in rej)
    if res.status == "optimal":
        independent_check(tight, res)
    else:
        assert res.status == "verification_failed" and res.cycles == []
        assert len(rej) == res.solver["verification"]["checked"]
    alt = O.search_path_result(tight, sr, reason="test")
    assert alt.status == "search_path" and alt.partition == (1,) * len(wb)
    assert alt.diagnostics["min_clearance_m"] >= tight.margin
    independent_check(tight, alt)


def test_choose_by_simulation_never_picks_a_candidate_that_fails_the_check():
    """A shortlisted alternative whose chain misses the goal (every bend +4 deg) is
    rejected before simulation; the chosen plan passes the independent check."""
    prob = problem("c_gentle")
    res = optimised("c_gentle")
    bad = np.clip(res.signed_bends + 4 * DEG, -prob.bend_limit, prob.bend_limit)
    assert O.verify_plan(prob, bad)["violations"]
    res2 = dataclasses.replace(res, alternatives=[((1,) * len(bad), bad)])
    out = O.choose_by_simulation(prob, res2, strategies=["ES1"], include_reference=False,
                                 explore=0)
    rej = [c for c in out.solver["shortlist"] if "rejected" in c]
    assert len(rej) == 1 and rej[0]["partition"] == [1] * len(bad)
    assert out.partition == res.partition
    independent_check(prob, out)


def test_predict_memo_returns_the_same_prediction_for_the_same_inputs():
    prob = problem("s_gentle")
    th, g, cyc, _ = O.naive_plan(prob)
    a = O.predict(prob, th, g, cyc, mode="fjm", strategy="ES1")
    calls = dict(O.PREDICT_STATS)
    b = O.predict(prob, th.copy(), g.copy(), list(cyc), mode="fjm", strategy="ES1",
                  record_rects=False)
    assert b is a and O.PREDICT_STATS["hits"] == calls["hits"] + 1
    assert O.PREDICT_STATS["simulations"] == calls["simulations"]
    # a different input is simulated afresh and differs
    c = O.predict(prob, th, g, cyc, mode="tdcr")
    assert c is not a and c.mode == "tdcr"
    # another problem object (same file) is never answered from the memo
    d = O.predict(load_problem(ROOT / "problems" / "s_gentle.toml"), th, g, cyc,
                  mode="fjm", strategy="ES1")
    assert d is not a
    assert d.metrics["peak_wall_force_n"] == pytest.approx(a.metrics["peak_wall_force_n"],
                                                           rel=1e-12)


def test_simulation_pool_gives_the_same_predictions_as_the_calling_process():
    """Two forked workers (real processes) simulate the naive plan's four FJM orders; the
    predictions equal the in-process ones exactly (the pool changes only the clock)."""
    prob = load_problem(ROOT / "problems" / "s_gentle.toml")   # a fresh object: no memo
    th, g, _cyc, ref = O.naive_plan(prob)
    jobs = [O.cycles_from_bends(ref, (1,) * len(ref), 2, O.strategy_order(s))
            for s in O.STRATEGIES]
    with O.SimPool(workers=2) as pool:
        assert pool.pool is not None
        for s, cyc in zip(O.STRATEGIES, jobs, strict=True):
            O.prefetch(prob, th, g, cyc, mode="fjm", strategy=s, record_rects=False)
        jobs0 = O.PREDICT_STATS.get("pool_jobs", 0)
        par = [O.predict(prob, th, g, cyc, mode="fjm", strategy=s, record_rects=False)
               for s, cyc in zip(O.STRATEGIES, jobs, strict=True)]
        assert O.PREDICT_STATS.get("pool_jobs", 0) == jobs0 + 4
    assert O._ACTIVE_POOL is None and pool.pool is None
    from planner import mechanics
    for s, cyc, p in zip(O.STRATEGIES, jobs, par, strict=True):
        want = mechanics.simulate(prob, th, g, cyc, mode="fjm", strategy=s, record_rects=False)
        assert p.strategy == s
        assert p.metrics["peak_wall_force_n"] == want.metrics["peak_wall_force_n"]
        assert p.forces == want.forces


# --------------------------------------------------------------------------- effort
def test_fast_effort_gives_a_verified_plan_with_fewer_simulations():
    """``effort="fast"`` (one warm start, at most 4 local-search partitions, one
    refinement step, screening without the start's simulation) on s_sharp: a plan that
    passes the independent check, recorded as "fast", from fewer simulations than the
    default; after the discrete choices (the naive plan competes) its simulated peak is
    not above the naive plan's."""
    prob = problem("s_sharp")
    full = optimised("s_sharp")
    fast = O.optimize(prob, simulate=False, effort="fast")
    assert fast.status == "optimal" and fast.solver["effort"] == "fast"
    assert full.solver["effort"] == "full"
    independent_check(prob, fast)
    n_fast = fast.solver["force_model_stats"]["simulations"]
    n_full = full.solver["force_model_stats"]["simulations"]
    assert n_fast < n_full, (n_fast, n_full)
    th, g, cyc, _ = O.naive_plan(prob)
    naive = O.predict(prob, th, g, cyc, mode="fjm", strategy="ES1", record_rects=False)
    res = O.choose_by_simulation(prob, fast)
    assert (res.predicted.metrics["peak_wall_force_n"]
            <= naive.metrics["peak_wall_force_n"] + 1e-9)


def test_unknown_effort_is_bad_input():
    with pytest.raises(BadInputError, match="--effort must be one of full, fast"):
        O.optimize(problem("c_gentle"), simulate=False, effort="slow")


def test_local_search_cap_limits_the_new_candidates():
    """``max_candidates`` caps the neighbours one round solves (c_gentle reference bends,
    the 12-slot chain's 11 merges cut to 3)."""
    prob = problem("c_gentle")
    ref = np.asarray(prob.reference_bends(), float)
    nlp = O.ChainNLP(prob, len(ref), force_model=O.ClearanceForceModel())
    best = nlp.solve((1,) * len(ref), "ES1", ref)
    seen = {best.partition: best}
    _b, n_new = O.local_partition_search(nlp, best, seen, "ES1", 4, rounds=1,
                                         max_candidates=3)
    assert n_new == 3 and len(seen) == 4
    assert len(O.partition_neighbours(best.partition, 4)) == 11


def test_dual_warm_resolve_after_reassignment_gives_the_same_solution():
    """Serpentine 120-segment chain (as the ``jsnake bench plan`` scaling rows: clearance
    model, DP partition, from the reference bends; 200 segments behave alike): the first
    solve's region assignment changes twice.  Re-solving from the previous multipliers
    (``dual_resolve``) reaches the same bends (1e-6 rad) and objective (1e-6 rel.) as the
    primal-only warm start, in fewer IPOPT iterations."""
    from planner.benchmarks.plan import serpentine_problem

    prob = serpentine_problem(120)
    ref = np.asarray(prob.reference_bends(), float)
    part = O.dp_partition(ref, 4, 1e-6)
    recs = {}
    for dual in (False, True):
        nlp = O.ChainNLP(prob, 120, force_model=O.ClearanceForceModel())
        nlp.dual_resolve = dual
        recs[dual] = nlp.solve(part, "ES1", ref)
        assert recs[dual].success and recs[dual].reassignments == 2
    np.testing.assert_allclose(nlp.bends_of(recs[True].x), nlp.bends_of(recs[False].x),
                               atol=1e-6)
    assert recs[True].objective == pytest.approx(recs[False].objective, rel=1e-6)
    assert recs[True].iterations < recs[False].iterations


def test_sampled_competitors_keep_the_users_cycle_limit():
    # Bug (review, session 3): the seeded random competitors of choose_by_simulation were
    # drawn with cycles of up to 4 slots whatever the optimisation was given, so
    # `jsnake plan problems/s_sharp.toml --max-cycle-segments 1` wrote cycles
    # [1, 2, 1, 2, 3, 1, 1, 1] (source "sampled").  Now they keep max_cycle_segments and
    # are not drawn at all for --partitions single.
    prob = problem("s_sharp")
    res = O.optimize(prob, simulate=False, max_cycle_segments=2, effort="fast")
    assert res.solver["max_cycle_segments"] == 2
    out = O.choose_by_simulation(prob, res, strategies=["ES1"], explore=8)
    sampled = [r for r in out.solver["shortlist"] if r["source"] == "sampled"]
    assert sampled                                  # they did compete
    assert all(max(r["partition"]) <= 2 for r in sampled)
    assert max(out.partition) <= 2
    single = O.optimize(prob, simulate=False, partitions="single", effort="fast")
    out1 = O.choose_by_simulation(prob, single, strategies=["ES1"], explore=8)
    assert not [r for r in out1.solver["shortlist"] if r["source"] == "sampled"]
    assert set(out1.partition) == {1}


def test_unconverged_predictions_never_win_the_discrete_choice(monkeypatch):
    # Every candidate's simulation reported "unconverged" (fault injected into the real
    # predictions): none may be chosen; the verified NLP plan comes back unchanged, with
    # the shortlist saying why (review, session 3: a rejected plan must never be returned
    # as the winner, and the reason must not be dropped).
    prob = problem("c_gentle")
    res = O.optimize(prob, simulate=False, effort="fast")
    real = O.predict

    def unconverged(*a, **k):
        pred = real(*a, **k)
        return None if pred is None else dataclasses.replace(pred, status="unconverged")

    monkeypatch.setattr(O, "predict", unconverged)
    out = O.choose_by_simulation(prob, res, strategies=["ES1"], explore=0)
    assert out.partition == res.partition
    np.testing.assert_array_equal(out.signed_bends, res.signed_bends)
    assert "no candidate's simulation converged" in out.solver["discrete_choice"]
    assert out.solver["shortlist"]
    assert all(r.get("rejected") == ["prediction unconverged"] for r in out.solver["shortlist"])
