"""The NLP's force objective agrees with the simulator (issue 5, "predicted wall force"):
the objective it reports is ``planner.mechanics.simulate``'s prediction of the returned
plan, and its linear model inside the trust region tracks the simulation for small steps
(real CasADi/IPOPT solves and real simulations; no mocks)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from planner import optimize as O
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def test_nlp_objective_is_the_simulated_peak_of_the_returned_plan():
    """c_gentle: the objective's peak equals simulate's peak of the same plan (rel 1e-4:
    the plan's bends are the NLP's snapped to exactly equal bends per cycle)."""
    prob = load_problem(ROOT / "problems" / "c_gentle.toml")
    res = O.optimize(prob, strategy="ES1", local_rounds=0)
    assert res.status == "optimal" and res.solver["force_model"] == "mechanics-simulation"
    sim_peak = 1e3 * res.predicted.metrics["peak_wall_force_n"]
    assert math.isclose(res.objective["force_peak_mN"], sim_peak, rel_tol=1e-4)
    # the screening scored each partition by its own simulation: distinct partitions,
    # distinct predictions (the CasADi core gave [1]*12 and [2, 4, 4, 2] the same peak)
    peaks = {tuple(c["partition"]): c["force_peak_mN"] for c in res.solver["candidates"]
             if c["success"]}
    assert len(peaks) >= 2 and len(set(np.round(list(peaks.values()), 6))) == len(peaks)


def test_linear_model_tracks_the_simulation_for_small_steps():
    """s_sharp about the reference bends, 0.5 deg random steps (seed 0): the NLP's
    linearised simulation peak is within a factor 1.5 of the simulated peak (measured
    1.00 under the mechanics model M3); the CasADi force core is not (reported, not
    asserted: bench/plan.md 'Force-model agreement')."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    a = O.model_agreement(prob, steps_deg=(0.5,), n_dirs=3, partitions=[])
    r = np.asarray(a["lin_ratio"])
    assert r.size == 3 and np.all(r <= 1.5) and np.all(r >= 1 / 1.5), r


def test_trust_region_steps_are_accepted_only_when_the_simulation_improves():
    """s_sharp, one segment per cycle, from the reference bends: the result is the start
    or a trial point the simulation judged, and no worse than the start under the
    simulation."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    ref = prob.reference_bends()
    nlp = O.ChainNLP(prob, len(ref))
    assert nlp.force_model.name == "mechanics-simulation"
    x0 = nlp.initial_x(ref)
    P, *_ = nlp.regions.assign(nlp.samples_of(x0))
    nlp.force_model.set_context((1,) * len(ref), "ES1")
    start = nlp._true_merit(x0, P, None)
    rec = nlp.solve((1,) * len(ref), "ES1", ref, max_outer=3)
    assert rec.success and rec.trials
    assert rec.objective <= start + 1e-9
    # the result is the start or one of the simulated trial points (an accepted step),
    # never a point the simulation did not judge
    judged = [start] + [true for _model, true, _step in rec.trials]
    assert any(math.isclose(v, rec.objective, rel_tol=1e-9, abs_tol=1e-9) for v in judged)



def _refine_trials(prob, partition=None, **attrs):
    """One refinement of ``prob``'s reference bends (one segment per cycle, 6
    linearisations at most) with force-model attributes ``attrs``; returns the record and
    the indices of its accepted and rejected trial steps (the acceptance rule of
    :meth:`ChainNLP._solve`, recomputed from the recorded model / simulated merits)."""
    ref = prob.reference_bends()
    n = len(ref)
    nlp = O.ChainNLP(prob, n)
    fm = nlp.force_model
    part = tuple(partition or (1,) * n)
    fm.reset()
    for k, v in attrs.items():
        setattr(fm, k, v)
    try:
        x0 = nlp.initial_x(nlp.project(ref, part))
        P, *_ = nlp.regions.assign(nlp.samples_of(x0))
        fm.set_context(part, "ES1")
        merit = nlp._true_merit(x0, P, None, part)
        rec = nlp.solve(part, "ES1", ref, max_outer=6)
    finally:        # the force model is cached per problem: back to the class defaults
        for k in attrs:
            fm.__dict__.pop(k, None)
    accepted, rejected = [], []
    for i, (pred, true, _step) in enumerate(rec.trials):
        act, prd = merit - true, merit - pred
        if act >= 0.1 * max(prd, 0.0) and act >= -1e-9:
            merit = true
            accepted.append(i)
        else:
            rejected.append(i)
    return rec, accepted, rejected


def test_refinement_ends_when_a_rejection_shrinks_the_trust_radius_below_min_trust():
    """s_sharp reference start, ``min_trust`` above the initial radius: the first rejected
    trial step is the last trial (the loop does not go on shrinking the radius).  With
    the defaults the same start makes more trials after a rejection."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    rec, _acc, rejected = _refine_trials(prob, min_trust=2.0 * O.SimulatedForceModel.trust,
                                         min_rel_gain=0.0)
    assert rec.success and rec.trials
    assert rejected and rejected[0] == len(rec.trials) - 1, (rejected, rec.trials)
    rec_d, _acc_d, rejected_d = _refine_trials(prob)
    assert rejected_d and rejected_d[0] < len(rec_d.trials) - 1, (rejected_d, rec_d.trials)


def test_refinement_ends_after_a_step_below_min_rel_gain():
    """s_sharp reference start, cycles (1, 2, 1, ...), ``min_rel_gain`` = 1 (every step
    gains less than the whole merit): the first accepted step after the restoration is
    the last trial."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    part = (1, 2) + (1,) * 9
    rec, accepted, _rej = _refine_trials(prob, part, min_rel_gain=1.0)
    # trial 0 restores feasibility (the start projected onto the partition is not
    # feasible: accepted whatever its gain); the next accepted step is the last trial
    later = [i for i in accepted if i > 0]
    assert rec.success and later == [len(rec.trials) - 1], (accepted, rec.trials)
