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
    0.96-1.00); the CasADi force core is not (it is reported, not asserted: bench/plan.md
    'Force-model agreement')."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    a = O.model_agreement(prob, steps_deg=(0.5,), n_dirs=3, partitions=[])
    r = np.asarray(a["lin_ratio"])
    assert r.size == 3 and np.all(r <= 1.5) and np.all(r >= 1 / 1.5), r


def test_trust_region_steps_are_accepted_only_when_the_simulation_improves():
    """s_sharp, one segment per cycle, from the reference bends: each accepted trial of
    the refinement lowers the simulated merit, and the result is no worse than the
    start under the simulation."""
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
    best = start
    for _model, true, _step in rec.trials:
        if true < best:
            best = true
    assert math.isclose(best, rec.objective, rel_tol=1e-9, abs_tol=1e-9)


def test_unconverged_simulation_counts_as_infinite_force():
    """s_sharp, centre-line bends on the partition (2, 4, 4, 2): the simulation does not
    converge (status "unconverged", peak 10347 mN measured); the NLP's true force of that
    plan is infinite, so no trust-region step or screened candidate can land on it."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    ref = np.asarray(prob.reference_bends(), float)
    part = (2, 4, 4, 2)
    fm = O.SimulatedForceModel(prob, "fjm", len(ref))
    b = O.ChainNLP.project_bends(ref, part, prob.bend_limit)
    fm.set_context(part, "ES1")
    _f, _m, pred = fm.simulate(b)
    assert pred.status == "unconverged"
    f, m = fm.true_forces(b)
    assert np.all(np.isinf(f)) and math.isinf(m)
    assert fm.stats["unconverged"] == 1
