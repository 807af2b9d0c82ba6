"""Analytic and property tests of the quasi-static chain model (planner.mechanics)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.errors import BadInputError
from planner.mechanics import (
    MechanicsParams,
    cycles_from_path,
    reference_env,
    simulate,
    strategy_order,
)
from planner.mechanics.chain import SAMPLE_T
from planner.mechanics.ftl import fjm_friction, fjm_friction_mean, fjm_passage, get_model
from planner.mechanics.params import load_params
from planner.robot import RobotSpec

SPEC = RobotSpec()
DEG = math.pi / 180


def _free_params(model, n_on):
    """Parameters of a chain with ``n_on`` deployed joints and no walls."""
    p = model.empty_params()
    sl = model.sl
    on = np.zeros(model.n)
    on[:n_on] = 1
    p[sl["seg_on"]] = on
    return p


def test_single_joint_under_a_known_couple_bends_by_m_over_k():
    # E = 1/2 K (q - Q)^2 - m phi_0 with phi_0 = h0 + q  =>  q = Q + m / K exactly
    model = get_model(SPEC, 12, 0, MechanicsParams())
    sl = model.sl
    p = _free_params(model, 1)
    K, Q, m = 0.02, 3 * DEG, 5e-4
    p[sl["K"]][0] = K
    p[sl["Q"]][0] = Q
    p[sl["load_m"]][0] = m
    z, res = model.solve(np.zeros(model.nz), p)
    assert res < 1e-9
    assert z[0] == pytest.approx(Q + m / K, abs=1e-9)
    assert np.allclose(z[1:12], 0.0, atol=1e-12)


def test_length_controlled_tendon_balances_the_joint_moment_of_eq1():
    # free head joint of stiffness K, tendon drawn in by the eq. (1) length change of a
    # 10 deg bend: at equilibrium the tendon moment T r sin(alpha - q/2) (-dl/dq of eq. 1)
    # equals K q, and T = kt (l(q) - l(0) + pull - e/2) (e = 1e-5 m, the C1 smoothing of
    # the tendon's positive part); the stretch T/kt leaves the joint short of 10 deg.
    model = get_model(SPEC, 12, 0, MechanicsParams())
    sl = model.sl
    p = _free_params(model, 1)
    r, a = SPEC.cap_radius, SPEC.tendon_polar

    def passage(q):
        return 2 * r * (1 - math.cos(a - q / 2))

    K, kt, cmd = 0.01, 5e4, 10 * DEG
    p[sl["K"]][0] = K
    p[sl["tc"]][0] = 1.0
    p[sl["steer"]] = (1.0, 0.0)           # left tendon held, right loose
    p[sl["pull"]] = (passage(0.0) - passage(cmd), 0.0)
    p[sl["kt"]] = kt
    z, res = model.solve(np.zeros(model.nz), p)
    q, T = z[0], z[12]
    assert res < 1e-9
    stretch = passage(q) - passage(0.0) + p[sl["pull"]][0]
    assert T == pytest.approx(kt * (stretch - 0.5e-5), rel=1e-9)
    assert z[13] == 0.0                   # the loose right tendon
    assert K * q == pytest.approx(T * r * math.sin(a - q / 2), rel=1e-6)
    assert 0.9 * cmd < q < cmd


def test_one_tendon_tension_loads_every_deployed_joint():
    # a tendon anchored in the tip runs through every deployed joint: one tension T gives
    # each joint i the moment T r sin(alpha - q_i/2) (eq. 1), balanced by K_i q_i; with
    # equal stiffness every joint bends the same; a loose tendon (steer = 0) carries none.
    model = get_model(SPEC, 12, 0, MechanicsParams())
    sl = model.sl
    p = _free_params(model, 4)
    r, a = SPEC.cap_radius, SPEC.tendon_polar
    p[sl["K"]][:4] = 0.05
    p[sl["tc"]][:4] = 1.0
    p[sl["steer"]] = (1.0, 0.0)
    p[sl["pull"]] = (4e-4, 0.0)
    p[sl["kt"]] = 5e4
    z, res = model.solve(np.zeros(model.nz), p)
    q, T = z[:4], z[12]
    assert res < 1e-9 and T > 0
    assert np.allclose(q, q[0], rtol=1e-9) and q[0] > 0.5 * DEG
    assert np.allclose(0.05 * q, T * r * np.sin(a - q / 2), rtol=1e-6)
    p[sl["steer"]] = (0.0, 0.0)
    z, res = model.solve(np.zeros(model.nz), p)
    assert res < 1e-9 and z[12] == 0.0 and np.allclose(z[:4], 0.0, atol=1e-12)


def test_segment_resting_on_the_wall_carries_half_its_weight():
    # one soft-jointed segment in a straight horizontal tube, gravity across the tube: the
    # wall at its distal end carries m g / 2 (moment balance about the joint; the proximal
    # end is held by the joint).  Small caps (r = 5 mm) make the joint a pin at the pole;
    # tolerance 1 % (tilt of the segment and the penalty's penetration).
    spec = RobotSpec(cap_radius=0.005)
    env = reference_env(spec, np.zeros(12), gravity=(0.0, -9.81))
    params = MechanicsParams(k_body=1e-6, segment_mass=0.01, k_contact=2e4)
    model = get_model(spec, 12, 0, params)
    sl = model.sl
    p = _free_params(model, 1)
    p[sl["K"]][0] = 1e-6
    p[sl["weight"]] = params.segment_mass * env.gravity
    z = np.zeros(model.nz)
    for _ in range(3):
        ev = model.evaluate(z, p)
        pm, phi = ev["pm"], ev["phi"].ravel()
        t = np.stack([np.cos(phi), np.sin(phi)], 1)
        X = (pm[:, None, :] + np.asarray(SAMPLE_T)[None, :, None] * spec.segment_length
             * t[:, None, :]).reshape(-1, 2)
        idx, _s, _lat, ok = env.assign(X)
        p[sl["samp_a"]] = env.pts[idx].ravel()
        p[sl["samp_n"]] = env.nrm[idx].ravel()
        p[sl["samp_R"]] = env.rad[idx]
        p[sl["samp_w"]] = ok.astype(float)
        z, res = model.solve(z, p)
    ev = model.evaluate(z, p)
    f = ev["samp_f"].ravel()[:3]
    W = params.segment_mass * 9.81
    assert res < 1e-9
    assert f[2] == pytest.approx(W / 2, rel=0.01)
    # force vectors: the wall pushes up (+y) against gravity
    assert ev["samp_fv"][2, 1] > 0


@pytest.mark.parametrize("mode", ["fjm", "tdcr"])
def test_straight_tube_no_contact_gives_zero_forces(mode):
    sb = np.zeros(12)
    env = reference_env(SPEC, sb)
    pred = simulate(None, sb, None, mode=mode, env=env, spec=SPEC,
                    params=MechanicsParams(), record_rects=False)
    assert pred.status == "ok"
    assert pred.metrics["peak_wall_force_n"] == 0.0
    for row in pred.forces.values():
        for v in row.values():
            assert v in (None, 0.0)
    assert pred.metrics["tip_error_m"] < 1e-9


def test_tendon_only_chain_in_a_bent_tube_touches_the_walls():
    sb = np.zeros(12)
    sb[2:10] = 10 * DEG
    env = reference_env(SPEC, sb)
    pred = simulate(None, sb, None, mode="tdcr", env=env, spec=SPEC,
                    params=MechanicsParams(), record_rects=False)
    assert pred.status == "ok"
    assert pred.metrics["peak_wall_force_n"] > 0.01


def _mirror_order(order):
    # FJM azimuths 45, 135, 225, 315 deg: mirroring the plane (e1 -> -e1) maps 1<->2, 3<->4
    return tuple({1: 2, 2: 1, 3: 4, 4: 3}[k] for k in order)


@settings(max_examples=12, deadline=None)
@given(st.lists(st.sampled_from([-10.0, -5.0, 0.0, 5.0, 10.0]), min_size=6, max_size=6))
def test_mirroring_a_planar_channel_mirrors_the_forces_tdcr(bends_deg):
    sb = np.zeros(8)
    sb[2:8] = np.radians(bends_deg)
    spec = SPEC.with_segments(8)
    params = MechanicsParams()
    a = simulate(None, sb, None, mode="tdcr", env=reference_env(spec, sb), spec=spec,
                 params=params, record_rects=False)
    b = simulate(None, -sb, None, mode="tdcr", env=reference_env(spec, -sb), spec=spec,
                 params=params, record_rects=False)
    for name in a.forces:
        for ph in a.forces[name]:
            va, vb = a.forces[name][ph], b.forces[name][ph]
            assert (va is None) == (vb is None)
            if va is not None:
                assert va == pytest.approx(vb, abs=2e-4)


def test_mirroring_mirrors_the_forces_fjm_with_the_mirrored_fjm_order():
    sb = np.zeros(12)
    sb[2:6] = 15 * DEG
    sb[6:10] = -15 * DEG
    params = MechanicsParams()
    ca_ = cycles_from_path(sb, None, "ES1")
    cb = [type(c)(c.segments, c.bend, math.pi - c.direction if c.bend else 0.0,
                  _mirror_order(c.fjm_order)) for c in ca_]
    a = simulate(None, sb, None, ca_, mode="fjm", env=reference_env(SPEC, sb), spec=SPEC,
                 params=params, record_rects=False)
    b = simulate(None, -sb, None, cb, mode="fjm", env=reference_env(SPEC, -sb), spec=SPEC,
                 params=params, record_rects=False)
    assert a.metrics["peak_wall_force_n"] == pytest.approx(b.metrics["peak_wall_force_n"],
                                                            rel=1e-3, abs=1e-5)
    for name in a.forces:
        for ph in a.forces[name]:
            va, vb = a.forces[name][ph], b.forces[name][ph]
            assert (va is None) == (vb is None)
            if va is not None:
                assert va == pytest.approx(vb, abs=5e-4)


def test_numpy_newton_and_casadi_rootfinder_agree():
    model = get_model(SPEC, 12, 0, MechanicsParams())
    sl = model.sl
    p = _free_params(model, 6)
    rng = np.random.default_rng(0)
    p[sl["K"]][:6] = 0.01 + 0.05 * rng.random(6)
    p[sl["Q"]][:6] = rng.normal(0, 5 * DEG, 6)
    p[sl["load_m"]][:6] = rng.normal(0, 2e-4, 6)
    p[sl["load_F"]][:12] = rng.normal(0, 0.05, 12)
    p[sl["tc"]][:6] = 1.0
    p[sl["steer"]] = (1.0, 1.0)           # both tendons held (antagonistic)
    p[sl["pull"]] = (3e-4, -1e-4)
    p[sl["kt"]] = 5e4
    z_np, res = model.solve(np.zeros(model.nz), p)
    rf = ca.rootfinder("rf_test", "newton", model.residual, {"abstol": 1e-12})
    z_ca = np.asarray(rf(np.zeros(model.nz), p)).ravel()
    assert res < 1e-9
    assert np.allclose(z_np, z_ca, atol=1e-9)


def test_casadi_force_terms_gradient_matches_finite_differences():
    from planner.mechanics import casadi_force_terms
    sb = np.zeros(12)
    sb[2:10] = 10 * DEG
    env = reference_env(SPEC, sb)
    b = ca.MX.sym("b", 12)
    params = MechanicsParams()
    ft = casadi_force_terms(None, b, mode="fjm", env=env, spec=SPEC, params=params,
                            stages=[6, 9, 12], bends_ref=sb)
    f = ca.Function("f", [b, ft.parameters], [ft.peak])
    g = ca.Function("g", [b, ft.parameters], [ca.gradient(ft.peak, b)])
    pv = ft.parameter_values
    x = sb + np.linspace(-1, 1, 12) * 0.5 * DEG
    val = float(f(x, pv))
    grad = np.asarray(g(x, pv)).ravel()
    assert np.isfinite(val) and val >= 0
    h = 1e-6
    for i in (0, 3, 5, 9):
        e = np.zeros(12)
        e[i] = h
        fd = (float(f(x + e, pv)) - float(f(x - e, pv))) / (2 * h)
        # rel 5e-4: the C1 contact penalty limits the central difference's accuracy
        assert grad[i] == pytest.approx(fd, rel=5e-4, abs=1e-5)


def test_fjm_friction_grows_with_bend_and_notably_above_10_deg():
    p = MechanicsParams(fjm_friction_base=0.0, fjm_friction_per_rad=1.0,
                        fjm_offset_friction=500.0, offset_smoothing=1e-9)
    outer = 0.75 * math.pi     # the FJM channel on the outer side of the bend (eq. 1)
    f = [float(fjm_friction(SPEC, p, np.array([d * DEG]), outer)[0]) for d in (5, 10, 15)]
    assert f[0] < f[1] < f[2]
    # below 10 deg only the linear term; above it the eq. (1) offset adds on top
    assert f[1] == pytest.approx(10 * DEG, rel=1e-6)
    over = 10 * DEG + (5 * DEG - 0.5e-3)    # the C1 smooth max with 1e-3 rad
    extra = 500.0 * (fjm_passage(over, outer, SPEC.fjm_polar, SPEC.cap_radius)
                     - fjm_passage(10 * DEG, outer, SPEC.fjm_polar, SPEC.cap_radius))
    assert f[2] == pytest.approx(15 * DEG + extra, rel=1e-6)


def test_fjm_friction_is_the_same_for_every_channel_and_the_mean_of_eq1():
    # docs/mechanics.md "Friction of the FJMs": one friction per joint passage for all four
    # FJMs, the eq. (1) offset term averaged over the channel azimuths (45..315 deg); at
    # 15 deg the outer channels' passages grow 0.68 mm beyond 10 deg and the inner ones
    # 0.19 mm (eq. 1), so the mean excess is 0.435 mm
    p = MechanicsParams(fjm_friction_base=0.0, fjm_friction_per_rad=0.0,
                        fjm_offset_friction=1000.0)
    bend = np.array([5 * DEG, 15 * DEG])
    f = fjm_friction_mean(SPEC, p, bend)
    each = [fjm_friction(SPEC, p, bend, az) for az in SPEC.fjm_azimuths]
    assert np.allclose(f, np.mean(each, axis=0), rtol=1e-12)
    assert f[0] == 0.0
    assert f[1] == pytest.approx(1000.0 * 0.435e-3, rel=0.02)


def test_strategy_orders_and_bad_inputs():
    assert strategy_order("ES1") == (1, 2, 3, 4)
    assert strategy_order("ES3") == (3, 4, 1, 2)
    with pytest.raises(BadInputError):
        strategy_order("ES5")
    sb = np.zeros(12)
    env = reference_env(SPEC, sb)
    with pytest.raises(BadInputError, match="mode"):
        simulate(None, sb, None, mode="snake", env=env, spec=SPEC)


def test_params_round_trip_and_bad_file(tmp_path):
    p = load_params()
    q = MechanicsParams.from_json(p.to_json())
    assert q == p
    bad = tmp_path / "bad.json"
    bad.write_text('{"k_body": "stiff"}')
    with pytest.raises(BadInputError, match="k_body"):
        load_params(bad)


@pytest.mark.parametrize("field,value", [("jammed_lock_fraction", 1.0),
                                         ("jammed_lock_fraction", -0.1),
                                         ("tendon_max_tension", 0.0)])
def test_params_file_out_of_range_is_bad_input_naming_the_field(tmp_path, field, value):
    # a lock fraction >= 1 would make the vented FJM's stiffness negative (M3)
    bad = tmp_path / "bad.json"
    bad.write_text(f'{{"{field}": {value}}}')
    with pytest.raises(BadInputError, match=field):
        load_params(bad)
