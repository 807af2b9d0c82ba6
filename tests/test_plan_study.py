"""The plan study's sampler, judge and local search (planner/benchmarks/plan_study.py):
sampled plans pass the same acceptance check as the NLP's results, seeded runs repeat,
and the judge / diagnosis reproduce ``planner.mechanics.simulate``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from planner import mechanics
from planner import optimize as opt
from planner.benchmarks import plan_study as ps
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def s_sharp():
    return load_problem(ROOT / "problems" / "s_sharp.toml")


@pytest.fixture(scope="module")
def samples(s_sharp):
    rng = np.random.default_rng(3)
    out = [ps.sample_plan(s_sharp, rng) for _ in range(3)]
    assert all(p is not None for p, _ in out)
    return [p for p, _ in out]


def test_sampled_plans_pass_the_nlp_acceptance_check(s_sharp, samples):
    n = s_sharp.robot.segment_count
    tol_tip = opt.TIP_FRACTION * s_sharp.goal.tolerance
    for p in samples:
        assert sum(p.partition) == n and max(p.partition) <= 4 and min(p.partition) >= 1
        assert len(p.cycle_bends) == len(p.partition)
        sb = p.slot_bends()
        # one tendon command per cycle: equal bends within a cycle
        j = 0
        for k, b in zip(p.partition, p.cycle_bends, strict=True):
            assert np.all(sb[j:j + k] == b)
            j += k
        v = opt.verify_plan(s_sharp, sb)
        assert v["violations"] == []
        assert v["min_clearance_m"] >= s_sharp.margin - 2e-5
        assert v["tip_error_m"] <= tol_tip + 1e-9
        assert np.max(np.abs(sb)) <= s_sharp.bend_limit + 1e-12
        assert p.strategy in mechanics.STRATEGIES


def test_seeded_sampler_repeats(s_sharp, samples):
    rng = np.random.default_rng(3)
    again = [ps.sample_plan(s_sharp, rng)[0] for _ in range(3)]
    assert [p.key() for p in again] == [p.key() for p in samples]
    other = ps.sample_plan(s_sharp, np.random.default_rng(4))[0]
    assert other.key() != samples[0].key()


def test_feasible_rejects_what_the_nlp_would_reject(s_sharp):
    ref = np.asarray(s_sharp.reference_bends(), float)
    assert ps.feasible(s_sharp, ref)["ok"]
    straight = np.zeros_like(ref)            # a straight body leaves the S channel
    v = ps.feasible(s_sharp, straight)
    assert not v["ok"] and any("clearance" in m for m in v["violations"])
    # a tip between the NLP's bound (0.8 x 2 mm) and the tolerance (2 mm): verify_plan
    # alone accepts it, the study's check (the NLP's bound) does not
    found = False
    for d in np.radians(np.arange(0.5, 10.0, 0.05)):
        b = ref.copy()
        b[-1] += d
        v = opt.verify_plan(s_sharp, b)
        if (not v["violations"] and opt.TIP_FRACTION * s_sharp.goal.tolerance + 1e-5
                < v["tip_error_m"] < s_sharp.goal.tolerance):
            found = True
            assert not ps.feasible(s_sharp, b)["ok"]
            break
    assert found


def test_judge_and_peak_location_reproduce_simulate(s_sharp):
    th, g, cycles, ref = opt.naive_plan(s_sharp)
    pred = mechanics.simulate(s_sharp, th, g, cycles, strategy="ES1", record_rects=False)
    judge = ps.Judge(s_sharp)
    ev = judge(ps.StudyPlan(tuple([1] * len(ref)), tuple(float(x) for x in ref), "ES1"))
    assert ev.peak_n == pytest.approx(pred.metrics["peak_wall_force_n"], rel=1e-12)
    assert ev.mean_n == pytest.approx(pred.metrics["mean_wall_force_n"], rel=1e-12)
    w = ps.peak_location(s_sharp, ref, cycles)
    assert w["peak_n"] == pytest.approx(pred.metrics["peak_wall_force_n"], rel=1e-12)
    assert 0 <= w["state"] < w["states"] == pred.diagnostics["states"]
    assert w["contact"].startswith(("ring", "wall"))


def test_local_search_keeps_feasible_and_never_worsens(s_sharp, samples):
    judge = ps.Judge(s_sharp)
    start = judge(samples[0])
    best, trace = ps.local_search(judge, samples[0], steps_deg=(1.0,), max_sims=6)
    assert judge.simulations <= 1 + 6
    assert best.check["ok"] and math.isfinite(best.peak_n)
    assert best.peak_n <= start.peak_n
    assert [pk for _, pk in trace] == sorted((pk for _, pk in trace), reverse=True)


# --------------------------------------------------------------------------- the optimiser hook
def test_fast_sampler_plans_pass_verify_plan_and_repeat(s_sharp):
    """planner.sampling (the draws choose_by_simulation weighs): every plan passes
    verify_plan and the NLP's tip bound with one bend per cycle; a seed repeats."""
    from planner import sampling
    plans = sampling.sample_feasible_plans(s_sharp, 3, seed=1)
    assert len(plans) == 3
    for part, b in plans:
        assert sum(part) == len(b) == 12 and max(part) <= 4
        v = ps.feasible(s_sharp, b)
        assert v["ok"], v["violations"]
        starts = np.cumsum((0,) + tuple(part))
        for j, k in zip(starts[:-1], part, strict=True):
            assert np.ptp(b[j:j + k]) == 0.0
    again = sampling.sample_feasible_plans(s_sharp, 3, seed=1)
    assert all(p == q and np.array_equal(a, c) for (p, a), (q, c) in zip(plans, again,
                                                                          strict=True))
    assert sampling.sample_feasible_plans(s_sharp, 0) == []


def _naive_result(prob):
    """The naive plan dressed as an optimiser result (the NLP candidate)."""
    from planner import kinematics as kin
    th, g, cycles, ref = opt.naive_plan(prob)
    chk = opt.verify_plan(prob, ref)
    return opt.OptimizeResult(
        status="optimal", bends=th, directions=g, signed_bends=ref.copy(),
        bend_vectors=kin.to_bend_vector(th, g), points=chk["points"], cycles=cycles,
        partition=tuple([1] * len(ref)), strategy="ES1", mode="fjm", predicted=None,
        objective={}, solver={}, diagnostics={})


def test_choose_by_simulation_weighs_sampled_plans(s_sharp):
    """explore=0: only the NLP candidate and the naive plan compete; explore=4: four
    seeded sampled plans compete too, each simulated, and the winner has the lowest
    score of all and passes the independent check."""
    res = _naive_result(s_sharp)
    base = opt.choose_by_simulation(s_sharp, res, strategies=["ES1"], explore=0)
    assert {c["source"] for c in base.solver["shortlist"]} == {"nlp", "reference"}
    out = opt.choose_by_simulation(s_sharp, res, strategies=["ES1"], explore=4)
    short = out.solver["shortlist"]
    sampled = [c for c in short if c["source"] == "sampled"]
    assert len(sampled) == 4 and all("rejected" not in c for c in sampled)
    best = min(short, key=lambda c: c["score"])
    assert out.solver["chosen_source"] == best["source"]
    assert list(out.partition) == best["partition"]
    assert out.predicted.metrics["peak_wall_force_n"] * 1e3 == pytest.approx(
        best["peak_mN"], rel=1e-12)
    # the same candidates as without sampling, plus the four sampled ones
    assert len(short) == len(base.solver["shortlist"]) + 4
    assert best["score"] <= min(c["score"] for c in base.solver["shortlist"])
    assert not opt.verify_plan(s_sharp, out.signed_bends)["violations"]


def _score(prob, out):
    w = opt.Weights()
    m = out.predicted.metrics
    dur = opt.estimate_duration(prob.robot, out.partition, mode=out.mode)
    return w.peak * 1e3 * m["peak_wall_force_n"] + w.mean * 1e3 * m["mean_wall_force_n"] \
        + w.time * dur


def test_sampled_competitors_never_make_the_choice_worse(s_sharp):
    """With the FJM orders enumerated, the choice with sampled competitors scores no
    worse than without them (the best non-sampled candidate's ES1..ES4 are enumerated
    too when a sampled plan wins the ES1 round)."""
    res = _naive_result(s_sharp)
    base = opt.choose_by_simulation(s_sharp, res, explore=0)
    out = opt.choose_by_simulation(s_sharp, res, explore=3)
    assert _score(s_sharp, out) <= _score(s_sharp, base) + 1e-9
    assert not opt.verify_plan(s_sharp, out.signed_bends)["violations"]
    if out.solver["chosen_source"] == "sampled":
        assert len(out.solver["strategies"]) == 4


def test_regression_sampled_es1_winner_hid_the_nlp_es2_plan_s_gentle_148_vs_184_mN():
    """Bug (first version of the sampled competitors, M3 parameters): on s_gentle a
    sampled plan won the ES1 round (184.2 mN) and only its FJM orders were enumerated,
    so the NLP plan, best with ES2 (148.9 mN), was lost.  Now, whenever a sampled plan
    wins the ES1 round, the best non-sampled candidate's orders are enumerated too and
    the chosen plan scores no worse than any of the 8 (the numbers moved with the M3.1
    refit; the situation -- a sampled ES1 winner -- still arises here)."""
    prob = load_problem(ROOT / "problems" / "s_gentle.toml")
    res = opt.optimize(prob, simulate=False)
    out = opt.choose_by_simulation(prob, res, explore=16)
    scored = [c for c in out.solver["shortlist"] if "score" in c]
    es1_winner = min(scored, key=lambda c: c["score"])
    assert es1_winner["source"] == "sampled"          # the situation of the bug
    nlp_row = min((c for c in scored if c["source"] != "sampled"), key=lambda c: c["score"])
    runner = out.solver["strategies_runner_up"]
    assert len(runner) == len(out.solver["strategies"]) == 4
    if out.solver["chosen_source"] == "sampled":
        tables = ((out.solver["strategies"], out.partition), (runner, nlp_row["partition"]))
    else:
        tables = ((out.solver["strategies"], out.partition), (runner, es1_winner["partition"]))
    w = opt.Weights()
    final = _score(prob, out)
    for table, part in tables:
        dur = opt.estimate_duration(prob.robot, part)
        for row in table:
            assert final <= w.peak * row["peak_mN"] + w.mean * row["mean_mN"] \
                + w.time * dur + 1e-9
    assert not opt.verify_plan(prob, out.signed_bends)["violations"]


def test_random_partition_unranks_all_partitions_order():
    """The uniform composition draw unranks a uniform index in all_partitions' order
    (the same draw as indexing the enumeration, which grows exponentially with n)."""
    from planner import sampling
    for n, L in ((12, 4), (9, 3), (6, 6)):
        c = sampling._composition_counts(n, L)
        allp = [tuple(p) for p in opt.all_partitions(n, L)]
        assert c[n] == len(allp)
        assert [sampling._unrank_composition(i, n, L, c) for i in range(len(allp))] == allp
    assert sampling._composition_counts(200, 4)[200] > 2 ** 62      # float path below
    p = sampling.random_partition(np.random.default_rng(0), 200, 4)
    assert sum(p) == 200 and max(p) <= 4


def test_sampler_budget_bounds_a_long_path():
    """Regression: on a 50-slot serpentine channel (49 polyline pieces) the first
    version enumerated every composition of 50 (> 1e14) and never returned; the
    deterministic budgets (screening cost, give-up after 256 fruitless chains) stop it."""
    from planner import sampling
    from planner.benchmarks.plan import serpentine_problem
    plans = sampling.sample_feasible_plans(serpentine_problem(50), 16, seed=0)
    st = sampling.STATS
    assert st["plans"] == len(plans) <= 16
    assert st["chains"] <= 256
