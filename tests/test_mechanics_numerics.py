"""The fast numerics of the mechanics model give the reference numerics' predictions.

Fast path: the Newton/LM loop in the model's compiled C library and the compiled sample
assignment kernel.  Reference path (``JSNAKE_MECH_REFERENCE=1`` / ``reference=True``):
the plain Python loop on CasADi's VM and numpy.  Physics is shared, so the two must give
the same predictions (issue 4 speed work: Table II cells within 0.01 mN or 1e-6
relative, metrics within 1e-6 relative, the same status and states).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from planner.mechanics import load_params, reference_env, simulate
from planner.mechanics.chain import assign_kernel
from planner.mechanics.ftl import get_model
from planner.problem import load_problem
from planner.robot import RobotSpec

ROOT = Path(__file__).resolve().parents[1]
SPEC = RobotSpec()
DEG = math.pi / 180

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None,
                                reason="no C compiler: there is no fast path to compare")


def _model(spec, n, n_rings):
    """The cached model a simulation of n joints past ``n_rings`` rings uses."""
    return get_model(spec, n, 2 * n_rings, load_params())


def _fast_ready(spec, n, n_rings=3):
    """Wait for the compiled library of that model; True if its C driver is loaded."""
    m = _model(spec, n, n_rings)
    assert m.wait_compiled(300.0), "the model library did not compile"
    return m._numeric()._newton is not None


def _both(monkeypatch, *args, **kw):
    monkeypatch.setenv("JSNAKE_MECH_REFERENCE", "1")
    ref = simulate(*args, **kw)
    monkeypatch.setenv("JSNAKE_MECH_REFERENCE", "0")
    fast = simulate(*args, **kw)
    return ref, fast


def _assert_same(ref, fast):
    """Same prediction.  Tolerances: Table II cells 0.01 mN or 1e-6 relative, metrics
    1e-6 relative (the brief of the speed work); per state, joint angles 1e-7 rad and
    forces 1e-3 mN: the two paths agree to round-off per solve, but every solve stops at
    a residual below 1e-9 N m and the steering servo at a head-angle tolerance, so two
    exact implementations can differ by ~1e-9 rad (measured: <= 2e-9 rad, 1.8e-7 N of
    tendon tension).  lambda_FTL is rasterised at 0.25 mm: such a shift may move one
    boundary cell, so it is compared to 1e-3 absolute (~10 cells of a 12-segment body)."""
    assert fast.status == ref.status
    assert [s.kind for s in fast.steps] == [s.kind for s in ref.steps]
    assert fast.diagnostics["unconverged_states"] == ref.diagnostics["unconverged_states"]
    for ck, phases in ref.forces.items():
        for ph, v in phases.items():
            w = fast.forces[ck][ph]
            if v is None or w is None:
                assert v is w, (ck, ph, v, w)
            else:
                assert abs(w - v) <= max(1e-5, 1e-6 * abs(v)), (ck, ph, v, w)  # 0.01 mN
    for k, v in ref.metrics.items():
        w = fast.metrics[k]
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(w), k
        elif k == "lambda_ftl":
            assert abs(w - v) <= 1e-3, (k, v, w)
        else:
            assert abs(w - v) <= 1e-6 * max(abs(v), 1e-9), (k, v, w)
    for a, b in zip(ref.steps, fast.steps, strict=True):
        assert a.phase == b.phase and a.ell == b.ell
        np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-7)
        np.testing.assert_allclose(b.ring_force, a.ring_force, rtol=1e-6, atol=1e-6)
        assert abs(b.wall_force - a.wall_force) <= 1e-6 * max(a.wall_force, 1.0)


@pytest.mark.parametrize("name", ["c_gentle", "s_sharp"])
@pytest.mark.parametrize("mode", ["fjm", "tdcr"])
def test_fast_numerics_equal_reference_on_the_paper_channels(monkeypatch, name, mode):
    prob = load_problem(ROOT / "problems" / f"{name}.toml")
    sb = np.asarray(prob.reference_bends(), float)
    assert _fast_ready(prob.robot, min(prob.robot.segment_count, len(sb)),
                       len(prob.checkpoints))
    b, d = np.abs(sb), np.where(sb >= 0, 0.0, math.pi)
    ref, fast = _both(monkeypatch, prob, b, d, mode=mode, params=load_params(),
                      record_rects=True)
    # all steps of 12 cycles (6 advance sub-steps per segment since M3.1; 3 gave 157 / 49)
    assert len(fast.steps) == (193 if mode == "fjm" else 85)
    _assert_same(ref, fast)


@pytest.mark.parametrize("seed,mode", [(3, "fjm"), (11, "tdcr")])
def test_fast_numerics_equal_reference_on_a_random_planar_route(monkeypatch, seed, mode):
    rng = np.random.default_rng(seed)
    sb = rng.uniform(-14.0, 14.0, 12) * DEG
    assert _fast_ready(SPEC, 12)
    ref, fast = _both(monkeypatch, None, sb, None, mode=mode, env=reference_env(SPEC, sb),
                      spec=SPEC, params=load_params(), record_rects=True)
    _assert_same(ref, fast)


def _same_residual(rf, rr, tol=1e-9):
    """Both converged (below tol: round-off decides the digits), or the same stall."""
    assert (rf < tol) == (rr < tol), (rf, rr)
    assert rr < tol or abs(rf - rr) <= 1e-6 * rr, (rf, rr)


def _contact_state(gravity):
    """(model, z0, p) of a 12-joint chain in a bent tube, started straight (far from its
    equilibrium: the walls push it), with or without gravity across the tube."""
    sb = np.array([10, 12, -8, 14, 9, -12, 11, 13, -10, 8, 12, 14], float) * DEG
    env = reference_env(SPEC, sb, gravity=gravity)
    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    params = load_params()
    sim = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "tdcr", params, reference=True)
    sim.ell = 12.0
    P, mj, _u = sim._params(None)
    z0 = np.zeros(sim.model.nz)
    z0[:mj] = 0.6 * sb[:mj]
    sim._assign(P, z0, mj)
    return sim.model, z0, P


@pytest.mark.parametrize("gravity,max_iter", [(None, 80), (None, 6), ((0.0, -9.81), 12)])
def test_compiled_newton_driver_equals_the_python_loop(gravity, max_iter):
    """One solve, fast against reference; a small max_iter stops the Newton phase early so
    the Levenberg-Marquardt phase of the driver runs too (and stalls where the Python loop
    stalls)."""
    model, z0, P = _contact_state(gravity)
    assert _fast_ready(SPEC, 12)
    assert model is _model(SPEC, 12, 3)
    zr, rr = model.solve(z0, P, max_iter=max_iter, reference=True)
    zf, rf = model.solve(z0, P, max_iter=max_iter)
    info = model._numeric().last_info
    assert info["phase"] == ("newton" if max_iter == 80 else "lm")
    np.testing.assert_allclose(zf, zr, rtol=0, atol=1e-9)
    _same_residual(rf, rr)
    if max_iter == 80:
        assert rr < 1e-9      # a real equilibrium, not a stalled solve


def test_compiled_newton_driver_equals_the_python_loop_on_shifted_steps(monkeypatch):
    """The uphill-step shift (Jacobi eigenvalue in C, LAPACK in numpy): every solve of the
    tendon-only C-Gentle run whose C solve took a shifted step, repeated on the Python
    loop."""
    prob = load_problem(ROOT / "problems" / "c_gentle.toml")
    sb = np.asarray(prob.reference_bends(), float)
    n = min(prob.robot.segment_count, len(sb))
    assert _fast_ready(prob.robot, n, len(prob.checkpoints))
    model = _model(prob.robot, n, len(prob.checkpoints))
    num = model._numeric()
    real = num.solve_report
    shifted = []

    def recording(z0, p, *a):
        out = real(z0, p, *a)
        if out is not None and num.last_info.get("shifts", 0) > 0:
            shifted.append((np.array(z0), np.array(p), out[:2]))
        return out

    monkeypatch.setattr(num, "solve_report", recording)
    simulate(prob, np.abs(sb), np.where(sb >= 0, 0.0, math.pi), mode="tdcr",
             params=load_params(), record_rects=False)
    monkeypatch.undo()
    assert len(shifted) >= 3
    for z0, p, (zf, rf) in shifted:
        zr, rr = model.solve(z0, p, reference=True)
        np.testing.assert_allclose(zf, zr, rtol=0, atol=1e-9)
        _same_residual(rf, rr)


def test_assign_kernel_equals_numpy_on_a_bent_tube():
    sb = np.array([12, -14, 9, 15, -6, 10], float) * DEG
    env = reference_env(SPEC, sb)
    assert assign_kernel() is not None
    rng = np.random.default_rng(5)
    s_true = rng.uniform(0.005, env.s_end - 0.005, 400)
    base = np.stack([np.interp(s_true, env.s, env.pts[:, 0]),
                     np.interp(s_true, env.s, env.pts[:, 1])], 1)
    x = base + rng.normal(0.0, 0.002, base.shape)
    guess = s_true + rng.normal(0.0, 0.002, len(s_true))
    ref = env.assign(x, s_guess=guess, window=0.008, reference=True)
    fast = env._assign_fast(x, guess, int(math.ceil(0.008 / env._ds)))
    assert fast is not None   # no point needs the global search at 2 mm scatter
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_array_equal(fast[3], ref[3])
    np.testing.assert_allclose(fast[1], ref[1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast[2], ref[2], rtol=0, atol=1e-15)
    # a point far from its guess goes to the global search, in both paths alike
    xf = np.vstack([x[:3], env.pts[-1] + [0.0, 0.001]])
    gf = np.concatenate([guess[:3], [0.0]])
    assert env._assign_fast(xf, gf, 16) is None
    np.testing.assert_array_equal(env.assign(xf, s_guess=gf, window=0.008)[0],
                                  env.assign(xf, s_guess=gf, window=0.008, reference=True)[0])


@pytest.mark.parametrize("ell", [1.0, 4.5, 9.25, 12.0])
def test_assign_state_kernel_equals_numpy(ell):
    """FtlSimulator._assign in C writes the same parameters as its numpy reference."""
    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    sb = np.array([10, 12, -8, 14, 9, -12, 11, 13, -10, 8, 12, 14], float) * DEG
    env = reference_env(SPEC, sb, ring_s=(0.004, 0.05, 0.1))
    sim = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", load_params())
    sim.tube_extra = 1e-4
    sim.ell = ell
    P, mj, _u = sim._params(None)
    z = sim._warm(mj)
    z[:mj] = 0.9 * sb[:mj]
    ev = sim.model.evaluate(z, P)
    Pf, Pr = P.copy(), P.copy()
    fast = sim._assign_fast(Pf, mj, ev)
    assert fast is not None
    got = (sim._ring_of.copy(), sim._last_s.copy(), sim._last_X.copy())
    ref = sim._assign_py(Pr, mj, ev)
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_allclose(fast[1], ref[1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(Pf, Pr, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(got[0], sim._ring_of)
    np.testing.assert_allclose(got[2], sim._last_X, rtol=0, atol=1e-15)
    assert (Pr[sim.sl["ring_w"]] > 0).any()      # a ring is being passed


def test_rasterise_kernel_gives_the_numpy_grid():
    """lambda_FTL's compiled rasterisation sets the same cells as metrics.rasterise."""
    from planner import metrics
    from planner.mechanics.chain import rasterise_kernel
    assert rasterise_kernel() is not None
    rng = np.random.default_rng(1)
    lo, res = np.array([-0.05, -0.06]), 2.5e-4
    shape = (int(0.15 / res), int(0.14 / res))
    for trial in range(24):
        k = int(rng.integers(1, 30))
        h = rng.uniform(-4, 4, k)
        if trial % 3 == 0:      # axis-parallel and diagonal rectangles (degenerate rows)
            h = rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 1e-12], k)
        rects = np.column_stack([rng.uniform(-0.02, 0.05, k), rng.uniform(-0.03, 0.04, k),
                                 h, rng.uniform(0, 0.02, k)])
        if trial % 4 == 1:      # corners on cell edges
            rects[:, :2] = np.round(rects[:, :2] / res) * res + lo
        ref = np.zeros(shape, bool)
        for r in rects:
            ref |= metrics.rasterise(r[None, :], lo, shape, res, 0.015)
        fast = metrics._rasterise_all(rects, lo, shape, res, 0.015)
        assert ref.any() and np.array_equal(fast, ref)


def test_without_a_compiler_the_fallback_path_gives_the_same_prediction(monkeypatch,
                                                                        tmp_path):
    """JSNAKE_NO_JIT=1 (a machine without gcc): no compiled driver or kernels, the fast
    path's fallbacks run (Python loop on the VM, numpy) and predict the same."""
    import json
    import os
    import subprocess
    import sys
    sb = [0.2, -0.15, 0.1, 0.25, -0.05, 0.12, 0.18, -0.2, 0.1, 0.05, 0.22, 0.15]
    code = (
        "import json, numpy as np\n"
        "from planner.mechanics import simulate, reference_env, load_params\n"
        "from planner.mechanics.chain import assign_kernel\n"
        "from planner.robot import RobotSpec\n"
        "spec = RobotSpec(); sb = np.array(" + repr(sb) + ")\n"
        "p = simulate(None, sb, None, mode='tdcr', env=reference_env(spec, sb), spec=spec,\n"
        "             params=load_params(), record_rects=False)\n"
        "print(json.dumps({'kernel': assign_kernel() is not None, 'status': p.status,\n"
        "  'states': len(p.steps), 'forces': p.forces,\n"
        "  'mean': p.metrics['mean_wall_force_n'], 'peak': p.metrics['peak_wall_force_n'],\n"
        "  'q': [float(x) for x in p.steps[-1].q]}))\n")
    env = dict(os.environ, JSNAKE_NO_JIT="1", JSNAKE_CACHE=str(tmp_path),
               JSNAKE_MECH_REFERENCE="0")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300, cwd=ROOT, check=True)
    plain = json.loads(out.stdout.strip().splitlines()[-1])
    assert plain["kernel"] is False
    assert list(tmp_path.iterdir()) == []          # nothing was compiled
    sba = np.array(sb)
    assert _fast_ready(SPEC, 12)
    monkeypatch.setenv("JSNAKE_MECH_REFERENCE", "0")
    fast = simulate(None, sba, None, mode="tdcr", env=reference_env(SPEC, sba), spec=SPEC,
                    params=load_params(), record_rects=False)
    assert fast.status == plain["status"] and len(fast.steps) == plain["states"]
    for ck, phases in fast.forces.items():
        for ph, v in phases.items():
            w = plain["forces"][ck][ph]
            assert (v is None) == (w is None)
            if v is not None:
                assert abs(v - w) <= max(1e-5, 1e-6 * abs(v)), (ck, ph, v, w)
    assert abs(fast.metrics["mean_wall_force_n"] - plain["mean"]) <= 1e-6 * plain["mean"]
    assert abs(fast.metrics["peak_wall_force_n"] - plain["peak"]) <= 1e-6 * plain["peak"]
    np.testing.assert_allclose(fast.steps[-1].q, plain["q"], rtol=0, atol=1e-8)


def test_deepcopied_simulator_has_its_own_compiled_buffers():
    """Regression: planner.optimize deep-copies simulators as checkpoints; with the fast
    path's cached ctypes handles that raised "ValueError: ctypes objects containing
    pointers cannot be pickled" (and a copy must not write into the original's buffers).
    A copy taken mid-run and the original both finish exactly like an uncopied run."""
    import copy

    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    sb = np.array([10, 12, -8, 14, 9, -12, 11, 13, -10, 8, 12, 14], float) * DEG
    env = reference_env(SPEC, sb)
    assert _fast_ready(SPEC, 12)
    params = load_params()

    def make():
        return FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "tdcr", params)

    sim = make()
    sim.solve_state("start", 0.0)
    sim.ell = 3.0
    sim.solve_state("advance", 1.0)          # fast caches exist now
    assert getattr(sim, "_akern", None) is not None
    twin = copy.deepcopy(sim, {id(o): o for o in (sim.model, env, env.rings, SPEC, params)})
    assert "_akern" not in twin.__dict__ and "_solve_ptrs" not in twin.__dict__
    for s in (sim, twin):
        s.ell = 5.0
        s.solve_state("advance", 1.0)
    a, b = sim.records[-1], twin.records[-1]
    np.testing.assert_array_equal(a.q, b.q)
    assert a.wall_force == b.wall_force
    ref = make()
    ref.solve_state("start", 0.0)
    for ell in (3.0, 5.0):
        ref.ell = ell
        ref.solve_state("advance", 1.0)
    np.testing.assert_array_equal(ref.records[-1].q, a.q)


@pytest.mark.parametrize("play", [0.0, 0.003])
def test_fjm_terms_vectorised_equals_the_loop(play):
    """FtlSimulator._fjm_terms_vec (fast path) gives _fjm_terms_loop's arrays exactly, for
    random jammed / vented / riding FJMs, depths and rest shapes (with and without the
    rail-tip dead band)."""
    import dataclasses

    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    params = dataclasses.replace(load_params(), fjm_channel_play=play)
    rng = np.random.default_rng(0)
    sb = rng.uniform(-0.2, 0.2, 12)
    env = reference_env(SPEC, sb)
    tips = 0
    for _ in range(200):
        sim = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", params)
        sim.ell = float(rng.choice([rng.uniform(0, 12), float(rng.integers(0, 13))]))
        for f in sim.fjms:
            f.jammed = bool(rng.random() < 0.7)
            f.depth = float(rng.choice([rng.uniform(0, 12), float(rng.integers(0, 13)),
                                        sim.ell]))
            f.rest = rng.uniform(-0.3, 0.3, sim.n_path + 1)
            if not f.jammed and rng.random() < 0.5:
                sim.riding.add(f.index)
        u = sim._joint_world()[2]
        loop, vec = sim._fjm_terms_loop(u), sim._fjm_terms_vec(u)
        for a, b in zip(loop, vec, strict=True):
            np.testing.assert_array_equal(b, a)
        tips += int(np.count_nonzero(loop[2]))
    assert (tips > 0) == (play > 0)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_friction_loads_vectorised_equals_the_loop(direction):
    """FtlSimulator._friction_loads_vec (fast path) gives _friction_loads_loop's dead loads
    exactly, for random depths, riding FJMs, joint angles (some bends beyond the 10 deg
    of the friction's offset term, or none) and slider sets."""
    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    rng = np.random.default_rng(1)
    sb = rng.uniform(-0.2, 0.2, 12)
    env = reference_env(SPEC, sb)
    nonzero = 0
    for _ in range(100):
        sim = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", load_params())
        sim.ell = float(rng.choice([rng.uniform(0, 12), float(rng.integers(0, 13))]))
        # bends up to 23 deg, or all below the 10 deg of the offset term
        amp = float(rng.choice([0.4, 0.17]))
        sim.z_by_body = {b: float(rng.uniform(-amp, amp)) for b in range(12)
                         if rng.random() < 0.9}
        for f in sim.fjms:
            f.depth = float(rng.uniform(0, 12))
            if rng.random() < 0.3:
                sim.riding.add(f.index)
        sliders = [int(i) for i in rng.permutation(4)[: int(rng.integers(0, 5))] + 1]
        loop = sim._friction_loads_loop(sliders, direction)
        vec = sim._friction_loads_vec(sliders, direction)
        for a, b in zip(loop, vec, strict=True):
            np.testing.assert_array_equal(b, a)
        nonzero += int(np.count_nonzero(loop[0]))
    assert nonzero > 0


def test_force_table_vectorised_equals_the_loop():
    """metrics.force_table (all states at once) gives the per-state loop's Table II cells
    exactly, for random phases, durations (zero ones too), passing masks and forces,
    including checkpoints and phases no segment passes (None) and means below the
    no-touch threshold (0)."""
    from types import SimpleNamespace

    from planner import metrics
    rng = np.random.default_rng(2)
    kinds = set()
    for _ in range(30):
        nr, n, m = int(rng.integers(1, 4)), 12, int(rng.integers(1, 60))
        recs = [SimpleNamespace(
            phase=int(rng.integers(1, 4)), duration=float(rng.choice([0.0, rng.uniform(0, 3)])),
            ring_force=np.where(rng.random((nr, n)) < 0.5, 0.0, rng.uniform(0, 0.01, (nr, n))),
            passing=rng.random((nr, n)) < 0.15) for _ in range(m)]
        names = [f"r{k}" for k in range(nr)]
        fast = metrics.force_table(names, recs, 1e-3)
        loop = metrics._force_table_loop(names, recs, 1e-3, 3)
        assert fast == loop
        kinds.update("none" if v is None else "zero" if v == 0 else "force"
                     for row in loop.values() for v in row.values())
    assert kinds == {"none", "zero", "force"}


def test_joint_stiffness_memo_follows_every_fjm_change():
    """FtlSimulator._joint_stiffness (fast path: memoised per FJM state, rail-tip
    quotients by np.divide) gives the reference path's parameter slices exactly after
    each change the cycle makes: ell, an FJM jammed / released / riding, its depth, a new
    rest array (as _jam assigns one) -- and the memo is really used between changes."""
    import dataclasses

    from planner.mechanics import cycles_from_path
    from planner.mechanics.ftl import FtlSimulator
    params = dataclasses.replace(load_params(), fjm_channel_play=0.003)
    rng = np.random.default_rng(4)
    sb = rng.uniform(-0.2, 0.2, 12)
    env = reference_env(SPEC, sb)
    fast = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", params, reference=False)
    ref = FtlSimulator(SPEC, env, sb, cycles_from_path(sb), "fjm", params, reference=True)
    hits = 0
    for _ in range(120):
        change = int(rng.integers(0, 5))
        i = int(rng.integers(0, 4))
        ell = float(np.round(rng.uniform(0, 12), 2))
        depth = float(rng.integers(0, 13))
        rest = rng.uniform(-0.3, 0.3, fast.n_path + 1)
        for sim in (fast, ref):
            f = sim.fjms[i]
            if change == 0:
                sim.ell = ell
            elif change == 1:
                f.jammed = not f.jammed
            elif change == 2:
                (sim.riding.discard if f.index in sim.riding else sim.riding.add)(f.index)
            elif change == 3:
                f.depth = depth
            elif change == 4:
                f.rest = rest.copy()            # a new array, as _jam assigns
        mj, _frac, u = fast._joint_world()
        first = fast._joint_stiffness(mj, u)
        again = fast._joint_stiffness(mj, u)
        hits += all(a is b for a, b in zip(first, again, strict=True))
        for a, b in zip(ref._joint_stiffness(mj, ref._joint_world()[2]), first, strict=True):
            np.testing.assert_array_equal(b, a)
    assert hits == 120
