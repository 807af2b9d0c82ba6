"""Regression tests of the quasi-static model's state solve (planner.mechanics.ftl).

Each test is named after a bug found in session 3 and states the failing numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import calibration as cal
from planner.mechanics import cycles_from_path, reference_env, simulate
from planner.mechanics.ftl import RING_GAP_REACH, FtlSimulator
from planner.mechanics.params import load_params
from planner.robot import RobotSpec

SPEC = RobotSpec()
DEG = math.pi / 180


def _scenario(name):
    return next(s for s in cal.load_scenarios() if s.name == name)


def _gap_setup(reference):
    """A simulator whose only ring sits in the middle of the joint gap between chain
    segments 4 and 5 (all joints at 15 deg: the caps are 2 r (1 - cos 7.5 deg) = 0.79 mm
    apart there), and the report of the body lying on the centre line."""
    sb = np.full(12, 15 * DEG)
    env0 = reference_env(SPEC, sb, ring_s=())
    sim0 = FtlSimulator(SPEC, env0, sb, cycles_from_path(sb), "fjm", load_params())
    sim0.ell = 9.0
    P, mj, _u = sim0._params(None)
    z = sim0._warm(mj)
    z[:mj] = sb[:mj]
    ev = sim0.model.evaluate(z, P)
    mid = 0.5 * (ev["pp"][4] + ev["pm"][5])
    s_ring = float(env0.project_s(mid)[0])
    env = reference_env(SPEC, sb, ring_s=(s_ring,))
    sim = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", load_params(),
                       reference=reference)
    sim.ell = 9.0
    P, mj, _u = sim._params(None)
    ev = sim.model.evaluate(z, P)
    return sim, P, mj, ev, mid


@pytest.mark.parametrize("reference", [False, True])
def test_ring_in_a_joint_gap_is_felt_by_the_nearer_segment_end(reference):
    # Bug (S-Sharp, ES1, default parameters): the middle ring sat in the 0.79 mm gap
    # between two rolling caps, no segment spanned it (along outside [0, 1] for all), so
    # no segment felt it; the body moved out through the ring, a segment then spanned it
    # again, and the assignment flipped between the two in 14 states until the
    # re-assignments ran out.  Now the nearer free segment end takes the ring.
    sim, P, mj, ev, mid = _gap_setup(reference)
    rcen = sim._ring_arrays()[2][0]
    assert np.linalg.norm(rcen - mid) < 1e-4          # the ring is in the gap
    phi = np.ravel(ev["phi"])
    along = [float(np.dot(rcen - ev["pm"][i], [math.cos(phi[i]), math.sin(phi[i])])) / sim.L
             for i in range(mj)]
    assert not any(0.0 <= a <= 1.0 for a in along)    # no segment spans it
    gap_out = min(min(abs(a - 1.0), abs(a)) for a in along) * sim.L
    assert 0.0 < gap_out <= RING_GAP_REACH
    sim._assign(P, None, mj, ev)
    w = P[sim.sl["ring_w"]]
    takers = np.nonzero(w > 0)[0]
    assert len(takers) == 1
    i = int(takers[0])
    assert i in (4, 5)
    assert P[sim.sl["ring_t"]][i] == (1.0 if i == 4 else 0.0)
    assert sim._ring_of[i] == 0


def test_ring_gap_rule_is_the_same_in_the_compiled_assignment():
    sim, P, mj, ev, _mid = _gap_setup(False)
    Pf, Pr = P.copy(), P.copy()
    fast = sim._assign_fast(Pf, mj, ev)
    if fast is None:
        pytest.skip("no C compiler: the compiled assignment is not available")
    ring_fast = sim._ring_of.copy()
    sim._assign_py(Pr, mj, ev)
    np.testing.assert_array_equal(ring_fast, sim._ring_of)
    np.testing.assert_allclose(Pf, Pr, rtol=0, atol=1e-15)
    assert (Pr[sim.sl["ring_w"]] > 0).sum() == 1


def test_s_sharp_assignment_settles_in_every_state():
    # Bug: 14 of 157 states of S-Sharp ES1 (ring flipping, above) left the re-assignment
    # loop unsettled and were recorded at the previous solve's angles under a newer,
    # never-solved assignment; the Table II cells moved with it (middle III 43 mN).
    sc = _scenario("S-Sharp")
    for strategy in ("ES1", "ES2"):
        pr = simulate(sc.problem, sc.bends, sc.directions, mode="fjm", strategy=strategy,
                      record_rects=False)
        assert pr.status == "ok"
        assert pr.diagnostics["assignment_unsettled"] == 0


def test_c_gentle_tendon_only_fine_steps_have_no_16_newton_spike():
    # Bug: with 24 advance sub-steps per segment, C-Gentle tendon-only recorded a
    # 16051 mN contact at state 271 (cycle 10, 10.875 slots deployed; its neighbours
    # 205-239 mN): the state left the re-assignment loop unsettled and was evaluated at
    # a never-solved assignment.  Now the last assignment is solved before recording.
    sc = _scenario("C-Gentle")
    params = load_params().with_values(substeps_per_segment=24)
    pr = simulate(sc.problem, sc.bends, sc.directions, mode="tdcr", params=params,
                  record_rects=False)
    peaks = np.array([r.peak_force for r in pr.steps])
    assert pr.status == "ok"
    assert peaks.max() < 1.0                          # N; the neighbours are ~0.2-0.3 N
    assert pr.diagnostics["assignment_unsettled"] == 0


def test_an_unsettled_state_is_recorded_at_an_equilibrium_of_its_own_assignment(monkeypatch):
    # The branch behind the 16 N fix: with a single solve / re-assign round, states whose
    # assignment moves are solved once more with the last assignment before they are
    # recorded, and counted; each record must then be an equilibrium (residual < 1e-6)
    # of the parameters it was recorded with, i.e. no record at a never-solved assignment.
    import planner.mechanics.ftl as ftl
    monkeypatch.setattr(ftl, "_ASSIGN_ROUNDS", 1)
    checked = []
    orig = ftl.FtlSimulator._record

    def record(self, kind, duration, P, z, mj, res):
        if mj:
            r, _jac = self.model._numeric().resjac_vm(z, P)   # residual at (z, P) itself
            checked.append(float(np.max(np.abs(np.asarray(r)))))
        return orig(self, kind, duration, P, z, mj, res)

    monkeypatch.setattr(ftl.FtlSimulator, "_record", record)
    sc = _scenario("S-Sharp")
    pr = simulate(sc.problem, sc.bends, sc.directions, mode="fjm", strategy="ES1",
                  record_rects=False)
    assert pr.diagnostics["assignment_unsettled"] > 0
    assert pr.status == "ok"
    assert max(checked) < 1e-6
