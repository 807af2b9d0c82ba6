"""Tests of planner.kinematics: eq. (1) properties, eq. (2) derived forms, chain FK, CasADi.

The independent 3D rolling-cap construction lives in tests/test_rolling_joint_3d.py.
Tolerances are stated per test; lengths in m, angles in rad.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import kinematics as K
from planner.robot import PROTOTYPE, RobotSpec

S = PROTOTYPE
R_CAP = S.cap_radius
ALPHA, BETA = S.tendon_polar, S.fjm_polar
MAXB = S.bend_limit_max
PROP = settings(max_examples=100, deadline=None, derandomize=True)

bends_st = st.floats(0.0, MAXB)
angles_st = st.floats(-2 * math.pi, 2 * math.pi)
psi_st = st.floats(math.radians(1.0), math.radians(30.0))
radius_st = st.floats(0.005, 0.1)


def l0(psi, r):
    """Straight passage length 2r(1 - cos psi)."""
    return 2 * r * (1 - np.cos(psi))


# ---------------------------------------------------------------------------
# eq. (1)
# ---------------------------------------------------------------------------
def test_passage_length_equals_printed_form_of_eq1():
    """Our cancellation-free form is algebraically the printed eq. (1) (1e-15 m)."""
    t, g, p = np.meshgrid(np.linspace(0, MAXB, 16), np.linspace(-np.pi, 3 * np.pi, 37),
                          np.radians([1, 5, 7.5, 20, 45]), indexing="ij")
    a = K.passage_length(t, g, p, R_CAP)
    b = K.passage_length_paper_form(t, g, p, R_CAP)
    assert a.shape == t.shape
    assert np.abs(a - b).max() < 1e-15


def test_passage_length_broadcasts():
    out = K.passage_length(np.zeros((3, 1)), np.zeros((1, 4)), ALPHA, R_CAP)
    assert out.shape == (3, 4)
    np.testing.assert_allclose(out, l0(ALPHA, R_CAP), rtol=1e-14)


@PROP
@given(twist=angles_st, psi=psi_st, r=radius_st)
def test_straight_joint_length_independent_of_twist(twist, psi, r):
    assert abs(K.passage_length(0.0, twist, psi, r) - l0(psi, r)) < 1e-15


@PROP
@given(bend=bends_st, twist=angles_st, psi=psi_st, r=radius_st)
def test_even_and_periodic_in_twist_and_nonnegative(bend, twist, psi, r):
    v = K.passage_length(bend, twist, psi, r)
    assert v >= 0
    assert abs(v - K.passage_length(bend, -twist, psi, r)) < 1e-16
    assert abs(v - K.passage_length(bend, twist + 2 * math.pi, psi, r)) < 1e-15


@PROP
@given(bend=st.floats(1e-4, MAXB), twist=angles_st, psi=psi_st, r=radius_st)
def test_inner_side_shortens_outer_side_lengthens(bend, twist, psi, r):
    """l - l0 = 2r[cos psi (1 - cos(t/2)) - sin psi sin(t/2) cos dg]: the channel shortens
    exactly when cos dg > tan(t/4)/tan psi; the whole outer half (cos dg <= 0) lengthens."""
    d = K.passage_length(bend, twist, psi, r) - l0(psi, r)
    c = math.cos(twist)
    crit = math.tan(bend / 4) / math.tan(psi)
    margin = 2 * r * math.sin(psi) * math.sin(bend / 2) * abs(c - crit)
    if margin > 1e-14:
        assert (d < 0) == (c > crit)
    if c <= 0:
        assert d > 0
    # the exactly-inner channel shortens while theta < 4 psi
    if bend < 4 * psi:
        assert K.passage_length(bend, 0.0, psi, r) < l0(psi, r)


@PROP
@given(bend=bends_st, gamma=angles_st, psi=psi_st, r=radius_st)
def test_four_channels_at_90deg_sum_and_first_order_cancellation(bend, gamma, psi, r):
    """Exact: sum_i l_i = 8r(1 - cos psi cos(t/2)) for any bend direction, so the total
    change is 8r cos psi (1 - cos(t/2)) = O(t^2) >= 0 (first order cancels, second does
    not).  Opposite channels: l(dg) + l(dg + pi) = 4r(1 - cos psi cos(t/2)) exactly, so
    their changes are antisymmetric to first order only."""
    az = np.array([0, 0.5, 1, 1.5]) * math.pi + 0.3
    ls = K.passage_length(bend, az - gamma, psi, r)
    total = 8 * r * (1 - math.cos(psi) * math.cos(bend / 2))
    assert abs(ls.sum() - total) < 1e-15
    dsum = (ls - l0(psi, r)).sum()
    assert 0 <= dsum + 1e-16
    assert dsum <= r * math.cos(psi) * bend ** 2 + 1e-16          # 8r cos psi (t^2/8)
    pair = (ls[0] - l0(psi, r)) + (ls[2] - l0(psi, r))
    assert abs(pair - 4 * r * math.cos(psi) * (1 - math.cos(bend / 2))) < 1e-15
    # first-order sizes: each change is -2r sin psi sin(t/2) cos dg + O(t^2)
    first = -2 * r * math.sin(psi) * math.sin(bend / 2) * np.cos(az - gamma)
    np.testing.assert_allclose(ls - l0(psi, r), first + 2 * r * math.cos(psi)
                               * (1 - math.cos(bend / 2)), atol=1e-15)


def test_first_order_cancellation_vanishes_with_bend():
    """Sum of changes / theta -> 0 (it is ~ r cos psi theta), while one channel's change /
    theta -> -r sin psi cos dg (nonzero)."""
    az = np.array([0, 0.5, 1, 1.5]) * math.pi
    ratios = []
    for t in [1e-1, 1e-2, 1e-3]:
        d = K.passage_length(t, az - 0.2, ALPHA, R_CAP) - l0(ALPHA, R_CAP)
        ratios.append(abs(d.sum()) / t)
        assert abs(d[0] / t + R_CAP * math.sin(ALPHA) * math.cos(0.2)) < R_CAP * t
    assert ratios[0] > 9 * ratios[1] > 81 * ratios[2]


@PROP
@given(t1=st.floats(0, 1), t2=st.floats(0, 1), psi=psi_st, r=radius_st)
def test_monotone_in_bend_at_zero_twist(t1, t2, psi, r):
    """At dg = 0 the length 4r sin^2((psi - t/2)/2) decreases for 0 <= t <= 2 psi (until
    the contact point reaches the outlet); at dg = pi it increases for all t."""
    a, b = sorted((t1 * 2 * psi, t2 * 2 * psi))
    if b - a > 1e-9:
        assert K.passage_length(b, 0.0, psi, r) < K.passage_length(a, 0.0, psi, r)
        assert K.passage_length(b, math.pi, psi, r) > K.passage_length(a, math.pi, psi, r)


def test_inner_tendon_closes_at_max_bend_for_prototype():
    """The alpha derivation (docs/conventions.md): at 15 deg the caps touch at the inner
    tendon outlet, so its passage length is zero."""
    assert K.passage_length(MAXB, 0.0, ALPHA, R_CAP) < 1e-15


# ---------------------------------------------------------------------------
# eq. (2), derived from eq. (1)
# ---------------------------------------------------------------------------
THETAS = np.linspace(0, MAXB, 31)


def test_eq2_derived_forms_equal_eq1():
    r = R_CAP
    for fn, psi, dg in [(K.eq2_tendon_inner, ALPHA, 0.0), (K.eq2_tendon_outer, ALPHA, math.pi),
                        (K.eq2_tendon_side, ALPHA, math.pi / 2),
                        (K.eq2_fjm_inner, BETA, math.pi / 4),
                        (K.eq2_fjm_outer, BETA, 3 * math.pi / 4)]:
        np.testing.assert_allclose(fn(THETAS, psi, r), K.passage_length(THETAS, dg, psi, r),
                                   rtol=0, atol=1e-15, err_msg=fn.__name__)
    d = K.eq2_lengths(S, THETAS)
    assert set(d) == {"tl", "tr", "ts", "ml", "mr"}
    np.testing.assert_allclose(d["mr"], K.passage_length(THETAS, math.pi / 4, BETA, r),
                               atol=1e-15)


def test_eq2_printed_tendon_forms_are_right():
    """l_tl, l_tr, l_ts as printed (2r(1 - cos(a +- t/2)), 2r(1 - cos a cos(t/2)))."""
    r, a, t = R_CAP, ALPHA, THETAS
    np.testing.assert_allclose(2 * r * (1 - np.cos(a + t / 2)),
                               K.passage_length(t, math.pi, a, r), atol=1e-15)
    np.testing.assert_allclose(2 * r * (1 - np.cos(a - t / 2)),
                               K.passage_length(t, 0.0, a, r), atol=1e-15)
    np.testing.assert_allclose(2 * r * (1 - np.cos(a) * np.cos(t / 2)),
                               K.passage_length(t, math.pi / 2, a, r), atol=1e-15)


def test_eq2_printed_fjm_forms_are_wrong():
    """Printed: l_ml = l(t, pi/4, b) = 2r(1 - cos b/cos b' cos(b' + t/2)), l_mr with
    (3 pi/4, b' - t/2), b' = atan(1/sqrt2 cos b).  Two errors: (i) b' must be
    atan(tan b / sqrt 2) (the printed one is ~35 deg instead of 3.54 deg and gives
    negative lengths); (ii) with the right b', the '+' form is eq. (1) at 3 pi/4 and the
    '-' form at pi/4: the arguments are swapped."""
    r, b, t = R_CAP, BETA, THETAS
    printed_bp = math.atan(math.cos(b) / math.sqrt(2))
    right_bp = math.atan(math.tan(b) / math.sqrt(2))
    assert abs(K.eq2_fjm_polar(b) - right_bp) < 1e-15
    assert math.degrees(printed_bp) > 35 and math.degrees(right_bp) < 3.6

    def form(bp, sign):
        return 2 * r * (1 - math.cos(b) / math.cos(bp) * np.cos(bp + sign * t / 2))

    # (i) printed beta': lengths go negative within the joint range (< -1 mm at 10 deg)
    assert form(printed_bp, -1)[t <= math.radians(10)].min() < -1e-3
    assert np.abs(form(printed_bp, +1) - K.passage_length(t, math.pi / 4, b, r))[1:].min() > 1e-4
    # (ii) swapped arguments
    np.testing.assert_allclose(form(right_bp, +1), K.passage_length(t, 3 * math.pi / 4, b, r),
                               atol=1e-15)
    np.testing.assert_allclose(form(right_bp, -1), K.passage_length(t, math.pi / 4, b, r),
                               atol=1e-15)
    assert np.abs(form(right_bp, +1) - K.passage_length(t, math.pi / 4, b, r))[1:].min() > 1e-6


# ---------------------------------------------------------------------------
# channel lengths through a chain
# ---------------------------------------------------------------------------
def test_channel_lengths_shapes_and_values():
    rng = np.random.default_rng(3)
    b = rng.uniform(0, MAXB, 7)
    g = rng.uniform(0, 2 * np.pi, 7)
    for kind, psi, az in [("tendon", ALPHA, S.tendon_azimuths), ("fjm", BETA, S.fjm_azimuths)]:
        L = K.channel_lengths(S, b, g, kind)
        assert L.shape == (7, 4)
        for k in range(7):
            for j in range(4):
                assert abs(L[k, j] - K.passage_length(b[k], az[j] - g[k], psi, R_CAP)) < 1e-16
        np.testing.assert_allclose(K.chain_channel_lengths(S, b, g, kind), L.sum(0), atol=1e-16)
        tw = K.channel_twists(S, g, kind)
        assert tw.shape == (7, 4) and tw.min() >= 0 and tw.max() < 2 * np.pi
    # batch dims
    assert K.channel_lengths(S, np.zeros((2, 5)), 0.0, "fjm").shape == (2, 5, 4)
    with pytest.raises(ValueError, match="tendon' or 'fjm"):
        K.channel_lengths(S, b, g, "cable")


def test_straight_chain_channel_totals():
    n = 12
    tot = K.chain_channel_lengths(S, np.zeros(n), np.zeros(n), "tendon")
    np.testing.assert_allclose(tot, n * l0(ALPHA, R_CAP), rtol=1e-13)


def test_planar_bend_tendon_lengths_use_eq2_labels():
    """A planar right turn (gamma = pi in the 2D convention) puts tendon 3 (azimuth pi) on
    the inner side: it gets l_tr, tendon 1 gets l_tl, tendons 2/4 l_ts."""
    t = math.radians(10)
    bends, dirs = K.signed_to_bends(np.array([-t]))
    L = K.channel_lengths(S, bends, dirs, "tendon")[0]
    d = K.eq2_lengths(S, t)
    np.testing.assert_allclose(L, [d["tl"], d["ts"], d["tr"], d["ts"]], atol=1e-16)


# ---------------------------------------------------------------------------
# joint geometry
# ---------------------------------------------------------------------------
@PROP
@given(bend=st.floats(0, 0.6), gamma=angles_st)
def test_joint_rotation_properties(bend, gamma):
    R = K.joint_rotation(bend, gamma)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert abs(np.linalg.det(R) - 1) < 1e-14
    want = [math.sin(bend) * math.cos(gamma), math.sin(bend) * math.sin(gamma), math.cos(bend)]
    np.testing.assert_allclose(R[:, 2], want, atol=1e-15)
    k = np.array([-math.sin(gamma), math.cos(gamma), 0.0])
    np.testing.assert_allclose(R @ k, k, atol=1e-15)            # rotation axis is k
    # rolling adds no rotation about e3: R is symmetric in the sense R(t) R(-t) = I
    np.testing.assert_allclose(R @ K.joint_rotation(-bend, gamma), np.eye(3), atol=1e-15)


def test_joint_gap_and_offset():
    t = np.linspace(0, MAXB, 9)
    np.testing.assert_allclose(K.joint_gap(S, t), 2 * R_CAP * (1 - np.cos(t / 2)), atol=1e-17)
    assert K.joint_gap(R_CAP, 0.0) == 0.0
    off = K.joint_offset(t, 0.7, R_CAP)
    np.testing.assert_allclose(np.linalg.norm(off, axis=-1), K.joint_gap(S, t), atol=1e-17)
    np.testing.assert_allclose(off[1:] / np.linalg.norm(off[1:], axis=-1, keepdims=True),
                               K.bisector(t[1:], 0.7), atol=1e-14)


@PROP
@given(bend=st.floats(0, 1), gamma=angles_st)
def test_bend_vector_round_trip(bend, gamma):
    b = K.to_bend_vector(bend, gamma)
    t, g = K.from_bend_vector(b)
    assert abs(t - bend) < 1e-15
    if bend > 1e-12:
        assert abs(math.remainder(float(g) - gamma, 2 * math.pi)) < 1e-12
    assert 0 <= g < 2 * math.pi


def test_from_bend_vector_zero_direction_is_zero():
    t, g = K.from_bend_vector(np.zeros((3, 2)))
    assert np.all(t == 0) and np.all(g == 0)


# ---------------------------------------------------------------------------
# forward kinematics
# ---------------------------------------------------------------------------
def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_chain(rng, n, limit=MAXB):
    return rng.uniform(0, limit, n), rng.uniform(0, 2 * np.pi, n)


def test_straight_chain_tip_is_entry_plus_nL():
    rng = np.random.default_rng(5)
    Q = random_rotation(rng)
    p = rng.normal(size=3)
    for n in (1, 2, 12, 100):
        fk = K.forward_kinematics(S, np.zeros(n), rng.uniform(0, 6, n), p, Q)
        assert fk.points.shape == (n + 1, 3) and fk.frames.shape == (n + 1, 3, 3)
        assert fk.poles.shape == (n, 2, 3) and fk.contacts.shape == (n, 3)
        np.testing.assert_allclose(fk.tip, p + n * S.segment_length * Q[:, 2], rtol=0,
                                   atol=1e-14)
        np.testing.assert_allclose(fk.points, p + np.arange(n + 1)[:, None]
                                   * S.segment_length * Q[:, 2], atol=1e-14)
        np.testing.assert_allclose(fk.frames, np.broadcast_to(Q, (n + 1, 3, 3)), atol=1e-15)
        np.testing.assert_allclose(fk.contacts, fk.points[:-1], atol=1e-15)


def test_fk_geometry_of_every_joint():
    """Checks of the chain built by FK against the rolling-cap geometry itself."""
    rng = np.random.default_rng(9)
    b, g = random_chain(rng, 40)
    Q = random_rotation(rng)
    fk = K.forward_kinematics(S, b, g, rng.normal(size=3), Q)
    L, r = S.segment_length, R_CAP
    P, D = fk.poles[:, 0], fk.poles[:, 1]
    e3 = fk.frames[1:, :, 2]
    np.testing.assert_allclose(np.linalg.norm(D - P, axis=-1), L, atol=1e-15)
    np.testing.assert_allclose(D - P, L * e3, atol=1e-15)
    np.testing.assert_allclose(fk.points[:-1], P, atol=0)
    np.testing.assert_allclose(fk.points[-1], D[-1], atol=0)
    # angle between consecutive axes = bend; axis tilts towards gamma in the proximal frame
    all_e3 = fk.frames[:, :, 2]
    ang = np.arccos(np.clip(np.sum(all_e3[:-1] * all_e3[1:], -1), -1, 1))
    np.testing.assert_allclose(ang, b, atol=1e-7)
    # at joints 1..n-1: sphere centres 2r apart, contact point on both spheres, gap
    C1 = D[:-1] - r * e3[:-1]
    C2 = P[1:] + r * e3[1:]
    np.testing.assert_allclose(np.linalg.norm(C2 - C1, axis=-1), 2 * r, atol=1e-15)
    M = fk.contacts[1:]
    np.testing.assert_allclose(np.linalg.norm(M - C1, axis=-1), r, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(M - C2, axis=-1), r, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(P[1:] - D[:-1], axis=-1), K.joint_gap(S, b[1:]),
                               atol=1e-15)
    # contact point sits r sin(t/2) off the proximal axis line
    rel = M - C1
    off = np.linalg.norm(rel - np.sum(rel * e3[:-1], -1, keepdims=True) * e3[:-1], axis=-1)
    np.testing.assert_allclose(off, r * np.sin(b[1:] / 2), atol=1e-15)
    # rolling adds no twist: frames[k]^T frames[k+1] is the joint rotation
    Rrel = np.swapaxes(fk.frames[:-1], -1, -2) @ fk.frames[1:]
    np.testing.assert_allclose(Rrel, K.joint_rotation(b, g), atol=1e-14)


def test_fk_outlet_distances_are_channel_lengths():
    """Channel outlets placed on the caps of the FK chain (azimuth c in each segment frame)
    are channel_lengths apart: chain FK and eq. (1) agree on what Delta-gamma is."""
    rng = np.random.default_rng(21)
    b, g = random_chain(rng, 25)
    fk = K.forward_kinematics(S, b, g, entry_rotation=random_rotation(rng))
    r = R_CAP
    for kind, psi, az in [("tendon", ALPHA, S.tendon_azimuths), ("fjm", BETA, S.fjm_azimuths)]:
        want = K.channel_lengths(S, b, g, kind)[1:]
        az = np.asarray(az)
        u = np.stack([np.sin(psi) * np.cos(az), np.sin(psi) * np.sin(az),
                      np.full(4, np.cos(psi))], -1)                      # (4, 3)
        v = u * [1, 1, -1]
        Fp, Fd = fk.frames[1:-1], fk.frames[2:]
        C1 = fk.poles[:-1, 1] - r * Fp[:, :, 2]
        C2 = fk.poles[1:, 0] + r * Fd[:, :, 2]
        out_p = C1[:, None] + r * np.einsum("kij,cj->kci", Fp, u)
        out_d = C2[:, None] + r * np.einsum("kij,cj->kci", Fd, v)
        np.testing.assert_allclose(np.linalg.norm(out_d - out_p, axis=-1), want, atol=1e-14)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30))
def test_fk_bends_from_frames_round_trip(seed, n):
    rng = np.random.default_rng(seed)
    b, g = random_chain(rng, n)
    b[rng.random(n) < 0.2] = 0.0
    fk = K.forward_kinematics(S, b, g, rng.normal(size=3), random_rotation(rng))
    b2, g2 = K.bends_from_frames(fk.frames)
    np.testing.assert_allclose(b2, b, atol=1e-13)
    ok = b > 1e-6
    np.testing.assert_allclose(np.remainder(g2[ok] - g[ok] + np.pi, 2 * np.pi) - np.pi, 0,
                               atol=1e-9)
    assert np.all(g2[~ok] == 0)
    fk2 = K.forward_kinematics(S, b2, g2, fk.points[0], fk.frames[0])
    np.testing.assert_allclose(fk2.points, fk.points, atol=1e-14)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1))
def test_fk_rotation_and_translation_invariance(seed):
    rng = np.random.default_rng(seed)
    b, g = random_chain(rng, 15)
    Q, R0 = random_rotation(rng), random_rotation(rng)
    p, t = rng.normal(size=3), rng.normal(size=3)
    a = K.forward_kinematics(S, b, g, p, R0)
    c = K.forward_kinematics(S, b, g, Q @ p + t, Q @ R0)
    np.testing.assert_allclose(c.points, a.points @ Q.T + t, atol=1e-14)
    np.testing.assert_allclose(c.contacts, a.contacts @ Q.T + t, atol=1e-14)
    np.testing.assert_allclose(c.poles, a.poles @ Q.T + t, atol=1e-14)
    np.testing.assert_allclose(c.frames, Q @ a.frames, atol=1e-14)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 20))
def test_planar_equals_3d_with_gamma_0_or_pi(seed, n):
    rng = np.random.default_rng(seed)
    k = rng.uniform(-MAXB, MAXB, n)
    xy = rng.normal(size=2)
    h = rng.uniform(-np.pi, np.pi)
    pl = K.planar_forward_kinematics(S, k, xy, h)
    d = np.array([np.cos(h), np.sin(h), 0.0])
    u = np.cross([0.0, 0.0, 1.0], d)
    R0 = np.column_stack([u, np.cross(d, u), d])
    b, g = K.signed_to_bends(k)
    sp = K.forward_kinematics(S, b, g, [xy[0], xy[1], 0.0], R0)
    for name in ("points", "frames", "poles", "contacts"):
        np.testing.assert_allclose(getattr(pl, name), getattr(sp, name), atol=1e-14,
                                   err_msg=name)
    assert np.all(pl.points[:, 2] == 0)


def test_planar_positive_bend_turns_left():
    fk = K.planar_forward_kinematics(S, np.full(6, math.radians(10)))
    assert fk.tip[1] > 0
    fk = K.planar_forward_kinematics(S, np.full(6, -math.radians(10)))
    assert fk.tip[1] < 0


@pytest.mark.parametrize("deg", [3.0, 10.0, 15.0])
def test_planar_uniform_bend_lies_on_circles(deg):
    """Uniform signed bend kappa at every joint: the proximal poles P_0..P_{n-1} are the
    vertices of a regular polygon (step |L d + gap e(h + k/2)| turning by kappa), so they
    lie on a circle of radius |step| / (2 sin(kappa/2)); the distal poles and the contact
    points lie on concentric circles."""
    kap = math.radians(deg)
    n = 20
    fk = K.planar_forward_kinematics(S, np.full(n, kap), (0.1, -0.2), 0.4)
    L, gap = S.segment_length, float(K.joint_gap(S, kap))
    step = math.sqrt(L * L + gap * gap + 2 * L * gap * math.cos(kap / 2))
    rad = step / (2 * math.sin(kap / 2))
    P = fk.poles[:, 0, :2]
    # circle through three vertices
    a, b, c = P[0], P[n // 2], P[-1]
    A = np.array([b - a, c - a]) * 2
    rhs = np.array([b @ b - a @ a, c @ c - a @ a])
    centre = np.linalg.solve(A, rhs)
    np.testing.assert_allclose(np.linalg.norm(P - centre, axis=-1), rad, rtol=1e-11)
    for pts in (fk.poles[:, 1, :2], fk.contacts[1:, :2]):
        dist = np.linalg.norm(pts - centre, axis=-1)
        assert np.ptp(dist) < 1e-12
    # centre is on the left (kappa > 0)
    left = np.array([-math.sin(0.4), math.cos(0.4)])
    assert (centre - P[0]) @ left > 0


def test_fk_batched_equals_single():
    rng = np.random.default_rng(2)
    b = rng.uniform(0, MAXB, (4, 3, 9))
    g = rng.uniform(0, 6, (4, 3, 9))
    fk = K.forward_kinematics(S, b, g, [0.0, 1.0, 2.0])
    assert fk.points.shape == (4, 3, 10, 3) and fk.frames.shape == (4, 3, 10, 3, 3)
    for i in range(4):
        for j in range(3):
            one = K.forward_kinematics(S, b[i, j], g[i, j], [0.0, 1.0, 2.0])
            np.testing.assert_allclose(fk.points[i, j], one.points, atol=1e-15)
            np.testing.assert_allclose(fk.frames[i, j], one.frames, atol=1e-15)
            np.testing.assert_allclose(fk.contacts[i, j], one.contacts, atol=1e-15)
    pl = K.planar_forward_kinematics(S, b[..., :5] - 0.1)
    assert pl.points.shape == (4, 3, 6, 3)
    np.testing.assert_allclose(pl.points[1, 2],
                               K.planar_forward_kinematics(S, b[1, 2, :5] - 0.1).points,
                               atol=1e-15)


def test_fk_long_chain_prefix_scan_matches_sequential_product():
    rng = np.random.default_rng(4)
    b, g = random_chain(rng, 1000)
    fk = K.forward_kinematics(S, b, g)
    R = np.eye(3)
    J = K.joint_rotation(b, g)
    for k in range(1000):
        R = R @ J[k]
    np.testing.assert_allclose(fk.frames[-1], R, atol=1e-12)


def test_fk_rejects_bad_entry_rotation():
    with pytest.raises(ValueError, match="not a rotation"):
        K.forward_kinematics(S, np.zeros(3), np.zeros(3), entry_rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="not a rotation"):
        K.forward_kinematics(S, np.zeros(3), np.zeros(3), entry_rotation=-np.eye(3))
    with pytest.raises(ValueError, match="entry_position"):
        K.forward_kinematics(S, np.zeros(3), np.zeros(3), entry_position=[0.0, 1.0])


def test_fk_uses_spec_segment_length_and_cap_radius():
    spec = RobotSpec(segment_length=0.02, cap_radius=0.03, tendon_polar=0.1, fjm_polar=0.05)
    fk = K.planar_forward_kinematics(spec, np.array([0.0, 0.2]))
    gap = 2 * 0.03 * (1 - math.cos(0.1))
    np.testing.assert_allclose(fk.points[1], [0.02 + gap * math.cos(0.1), gap * math.sin(0.1),
                                              0], atol=1e-16)


# ---------------------------------------------------------------------------
# CasADi building blocks
# ---------------------------------------------------------------------------
def _num(expr_fn, *args):
    syms = [ca.SX.sym(f"a{i}") for i in range(len(args))]
    f = ca.Function("f", syms, [expr_fn(*syms)])
    return np.array(f(*args))


@pytest.mark.parametrize("bend", [0.0, 1e-9, 1e-4, 0.1, MAXB, 0.4999, 0.5, 0.5001, 1.2, 2.5])
def test_casadi_joint_rotation_offset_and_length_equal_numpy(bend):
    """Both sides of the series/exact switch (theta = 0.5 rad) and tiny bends."""
    for gamma in (0.0, 0.9, 4.0):
        bx, by = bend * math.cos(gamma), bend * math.sin(gamma)
        np.testing.assert_allclose(_num(K.casadi_joint_rotation, bx, by),
                                   K.joint_rotation(bend, gamma), atol=1e-15)
        np.testing.assert_allclose(
            _num(lambda x, y: K.casadi_joint_offset(x, y, R_CAP), bx, by).ravel(),
            K.joint_offset(bend, gamma, R_CAP), atol=1e-17)
        for c, psi in [(0.3, ALPHA), (2.0, BETA)]:
            got = _num(lambda x, y, c=c, psi=psi: K.casadi_passage_length(x, y, c, psi, R_CAP),
                       bx, by)
            assert abs(got.item() - K.passage_length(bend, c - gamma, psi, R_CAP)) < 1e-16


def test_casadi_fk_equals_numpy_and_jacobian_is_finite_at_zero_bend():
    n = 12
    rng = np.random.default_rng(8)
    x, y = ca.SX.sym("x", n), ca.SX.sym("y", n)
    Q, p0 = random_rotation(rng), rng.normal(size=3)
    P, F = K.casadi_forward_kinematics(S, x, y, p0, Q)
    assert P.shape == (3, n + 1) and len(F) == n + 1
    z = ca.vertcat(x, y)
    tipx = P[0, n]
    f = ca.Function("f", [z], [P, F[-1], ca.jacobian(P[:, n], z), ca.hessian(tipx, z)[0]])
    b, g = random_chain(rng, n)
    bv = K.to_bend_vector(b, g)
    fk = K.forward_kinematics(S, b, g, p0, Q)
    Pn, Fn, _, _ = f(np.concatenate([bv[:, 0], bv[:, 1]]))
    np.testing.assert_allclose(np.array(Pn).T, fk.points, atol=1e-15)
    np.testing.assert_allclose(np.array(Fn), fk.frames[-1], atol=1e-14)
    # at zero bend: finite Jacobian and Hessian; Jacobian equals central differences
    Pz, _, Jz, Hz = f(np.zeros(2 * n))
    Jz, Hz = np.array(Jz), np.array(Hz)
    assert np.all(np.isfinite(Jz)) and np.all(np.isfinite(Hz))
    np.testing.assert_allclose(np.array(Pz)[:, -1], p0 + n * S.segment_length * Q[:, 2],
                               atol=1e-15)
    h = 1e-6
    fd = np.zeros((3, 2 * n))
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        tp = [K.forward_kinematics(S, *K.from_bend_vector(np.stack([v[:n], v[n:]], -1)), p0,
                                   Q).tip for v in (e, -e)]
        fd[:, i] = (tp[0] - tp[1]) / (2 * h)
    np.testing.assert_allclose(Jz, fd, atol=1e-9)
    # tip moves sideways by (n - k) L per unit bend of joint k (lever arm), not along e3
    lever = (n - np.arange(n)) * S.segment_length
    np.testing.assert_allclose(Jz[:, :n], np.outer(Q[:, 0], lever), atol=1e-15)
    np.testing.assert_allclose(Jz[:, n:], np.outer(Q[:, 1], lever), atol=1e-15)


def test_casadi_fk_works_with_mx():
    n = 4
    x, y = ca.MX.sym("x", n), ca.MX.sym("y", n)
    P, _ = K.casadi_forward_kinematics(S, x, y)
    f = ca.Function("f", [x, y], [P, ca.jacobian(P, ca.vertcat(x, y))])
    Pz, Jz = f(np.zeros(n), np.zeros(n))
    assert np.all(np.isfinite(np.array(Jz)))
    np.testing.assert_allclose(np.array(Pz)[2], np.arange(n + 1) * S.segment_length, atol=1e-15)


def test_entry_base_option_rolls_joint0_on_a_virtual_base_cap():
    """entry="base": the entry is the distal pole of a base segment along the entry
    direction; joint 0 is then a full rolling-cap joint (tangent spheres, gap), and
    the whole chain is the "slot" chain shifted by joint 0's offset."""
    rng = np.random.default_rng(31)
    b, g = random_chain(rng, 8)
    Q, p = random_rotation(rng), rng.normal(size=3)
    fb = K.forward_kinematics(S, b, g, p, Q, entry="base")
    fs = K.forward_kinematics(S, b, g, p, Q)
    shift = Q @ K.joint_offset(b[0], g[0], R_CAP)
    np.testing.assert_allclose(fb.points, fs.points + shift, atol=1e-15)
    C1 = p - R_CAP * Q[:, 2]
    C2 = fb.poles[0, 0] + R_CAP * fb.frames[1, :, 2]
    assert abs(np.linalg.norm(C2 - C1) - 2 * R_CAP) < 1e-15
    assert abs(np.linalg.norm(fb.contacts[0] - C1) - R_CAP) < 1e-15
    assert abs(np.linalg.norm(fb.contacts[0] - C2) - R_CAP) < 1e-15
    k = rng.uniform(-MAXB, MAXB, 8)
    pl = K.planar_forward_kinematics(S, k, (0.0, 0.0), 0.0, entry="base")
    bb, gg = K.signed_to_bends(k)
    R0 = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(pl.points, K.forward_kinematics(S, bb, gg, np.zeros(3), R0,
                                                               entry="base").points, atol=1e-15)
    x, y = ca.SX.sym("x", 8), ca.SX.sym("y", 8)
    P, _ = K.casadi_forward_kinematics(S, x, y, p, Q, entry="base")
    bv = K.to_bend_vector(b, g)
    np.testing.assert_allclose(np.array(ca.Function("f", [x, y], [P])(bv[:, 0], bv[:, 1])).T,
                               fb.points, atol=1e-15)
    with pytest.raises(ValueError, match="'slot' or 'base'"):
        K.forward_kinematics(S, b, g, entry="tip")


@PROP
@given(bend=bends_st, gamma=angles_st, twist=angles_st)
def test_negative_bend_is_opposite_direction(bend, gamma, twist):
    """Documented: a negative bend equals |bend| with the direction (or Delta-gamma) + pi."""
    assert abs(K.passage_length(-bend, twist, ALPHA, R_CAP)
               - K.passage_length(bend, twist + math.pi, ALPHA, R_CAP)) < 1e-16
    np.testing.assert_allclose(K.joint_rotation(-bend, gamma),
                               K.joint_rotation(bend, gamma + math.pi), atol=1e-15)
    np.testing.assert_allclose(K.joint_offset(-bend, gamma, R_CAP),
                               K.joint_offset(bend, gamma + math.pi, R_CAP), atol=1e-17)


def test_regression_channel_twists_returned_exactly_2pi():
    """Bug: channel_twists used np.mod alone, and mod(0 - 1e-17, 2 pi) rounds to exactly
    2 pi, outside the documented [0, 2 pi) (tendon 1 at a bend direction of 1e-17 rad)."""
    tw = K.channel_twists(S, np.array([1e-17, -1e-17, 2 * math.pi]), "tendon")
    assert tw.min() >= 0 and tw.max() < 2 * math.pi
    assert tw[0, 0] == 0.0 and tw[2, 0] == 0.0
    np.testing.assert_allclose(tw[1, 0], 1e-17, atol=0)
    _, g = K.from_bend_vector(np.array([[1.0, -1e-300], [1.0, -1e-17]]))
    assert np.all((g >= 0) & (g < 2 * math.pi))


def test_regression_casadi_fk_row_vector_was_one_joint():
    """Bug: n was bx.shape[0], so a 1 x n CasADi row vector of bend vectors silently built
    a ONE-joint chain (points 3 x 2 instead of 3 x (n+1))."""
    n = 5
    x, y = ca.MX.sym("x", 1, n), ca.MX.sym("y", 1, n)
    P, F = K.casadi_forward_kinematics(S, x, y)
    assert P.shape == (3, n + 1) and len(F) == n + 1
    b = np.linspace(0.0, MAXB, n)
    g = np.linspace(0.0, 3.0, n)
    bv = K.to_bend_vector(b, g)
    got = np.array(ca.Function("f", [x, y], [P])(bv[:, 0][None, :], bv[:, 1][None, :]))
    np.testing.assert_allclose(got.T, K.forward_kinematics(S, b, g).points, atol=1e-15)
    with pytest.raises(ValueError, match="same length"):
        K.casadi_forward_kinematics(S, ca.SX.sym("x", 3), ca.SX.sym("y", 4))
