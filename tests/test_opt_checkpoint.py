"""Finite differences of the simulation from per-cycle checkpoints
(:class:`planner.optimize.CheckpointedSimulation`) give what a full
``planner.mechanics.simulate`` of the perturbed plan gives (real simulations)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner import optimize as O
from planner.mechanics import simulate
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("partition", [(1,) * 12, (2, 4, 4, 2)])
def test_resumed_cycles_equal_a_full_simulation(partition):
    """s_sharp reference bends: the base run equals simulate exactly (stage peaks and
    mean, rel 1e-9); cycles 1, 2 and the last perturbed by -2.9 deg and resumed from its checkpoint
    equals the full simulation of the perturbed plan within rel 1e-5 + 1e-3 mN (the
    resumed run re-solves the checkpoint's state once; measured <= 2e-3 mN on 1695 mN)."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    b = np.asarray(prob.reference_bends(), float)
    order = (1, 2, 3, 4)

    def full(bends):
        th, g = O.split_bends(bends, 2)
        cyc = O.cycles_from_bends(bends, partition, 2, order)
        pred = simulate(prob, th, g, cyc, record_rects=False)
        return O._stage_summary(pred.steps, 12)

    ck = O.CheckpointedSimulation(prob, "fjm")
    fb, mb = O._stage_summary(ck.base(b, O.cycles_from_bends(b, partition, 2, order)), 12)
    f0, m0 = full(b)
    np.testing.assert_allclose(fb, f0, rtol=1e-9, atol=1e-9)
    assert mb == pytest.approx(m0, rel=1e-9)
    changed = []
    for c in (1, 2, len(partition) - 1):
        bp = b.copy()
        j = sum(partition[:c])
        bp[j:j + partition[c]] -= 0.05
        fr, mr = O._stage_summary(ck.resume(c, bp, O.cycles_from_bends(bp, partition, 2,
                                                                        order)), 12)
        fs, ms = full(bp)
        np.testing.assert_allclose(fr, fs, rtol=1e-5, atol=1e-3)
        assert mr == pytest.approx(ms, rel=1e-5, abs=1e-3)
        changed.append(float(np.max(np.abs(fs - f0))))
    assert max(changed) > 1.0, changed            # a perturbation changed the forces


def test_forked_finite_differences_equal_the_sequential_ones():
    """s_sharp reference bends, one segment per cycle: a linearisation whose resumes are
    dealt to a forked worker (``fd_workers = 2``) is identical (bitwise) to the
    sequential one, for the first linearisation of a model (its first resume verified
    in-process) and a second one (every resume shared out)."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    b = np.asarray(prob.reference_bends(), float)
    part = (1,) * len(b)
    b2 = b.copy()
    b2[3] += 1e-3
    out = {}
    for w in (1, 2):
        O._PREDICT_CACHE.clear()
        fm = O.SimulatedForceModel(prob, "fjm", len(b))
        fm.fd_workers = w
        out[w] = (fm.values(b, part, "ES1"), fm.values(b2, part, "ES1"))
        assert fm.stats["resumed"] == 2 * len(b)
        assert "fd_worker_errors" not in fm.stats and fm.use_checkpoints
    for a, c in zip(out[1], out[2], strict=True):
        np.testing.assert_array_equal(a, c)
    assert np.max(np.abs(out[1][0] - out[1][1])) > 0     # the two points differ


def test_kept_checkpoints_give_the_linearisation_of_a_base_run():
    """s_sharp reference bends, one segment per cycle: a linearisation about bends whose
    full simulation kept its checkpoints (``true_forces(keep_checkpoints=True)``, as the
    trust-region loop simulates an accepted step) runs no base run of its own
    (``checkpoint_bases`` stays 0, ``checkpoint_reused`` 1) and is identical (bitwise) to
    one that ran its own base run."""
    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    b = np.asarray(prob.reference_bends(), float)
    part = (1,) * len(b)
    out = {}
    for keep in (False, True):
        O._PREDICT_CACHE.clear()
        fm = O.SimulatedForceModel(prob, "fjm", len(b))
        fm.set_context(part, "ES1")
        fm.true_forces(b, keep_checkpoints=keep)
        out[keep] = fm.values(b, part, "ES1")
        assert fm.stats.get("checkpoint_bases", 0) == (0 if keep else 1)
        assert fm.stats.get("checkpoint_reused", 0) == (1 if keep else 0)
        assert fm.use_checkpoints
    np.testing.assert_array_equal(out[False], out[True])
    assert np.any(out[True][12:12 + 12 * len(b)] != 0)     # a non-zero Jacobian
