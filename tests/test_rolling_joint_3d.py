"""Independent 3D check of eq. (1): roll one spherical cap on another and measure.

Nothing here uses planner.kinematics except the function under test.  The joint is
built from first principles:

* proximal body fixed, distal pole at the origin, axis +z; its cap is the sphere of
  radius r centred at C1 = (0, 0, -r).  The distal body's cap is the sphere centred at
  C2 = (0, 0, +r) in the straight pose (the poles touch).
* Channel outlets are 3D points on each cap at polar angle psi from the body's axis and
  azimuth c in the body's own frame: proximal ``C1 + r (sin psi cos c, sin psi sin c,
  cos psi)``; distal (body-fixed, facing back) ``C2 + R (r (sin psi cos c,
  sin psi sin c, -cos psi))``.
* The distal body then rolls WITHOUT SLIPPING AND WITHOUT SPIN on the fixed cap in the
  direction gamma: angular velocity omega = k = (-sin gamma, cos gamma, 0) (unit,
  perpendicular to the contact normal), and the body point at the current contact
  point M = C1 + r (C2 - C1)/|C2 - C1| has zero velocity, so ``dC2/dt = omega x
  (C2 - M)`` and ``dR/dt = [omega]x R``.  Integrating (RK4) for time theta tilts the
  distal axis by theta towards gamma.  Tangency (|C2 - C1| = 2r) is verified after the
  roll, not assumed.
* The passage length is the Euclidean distance between the proximal outlet and the
  distal outlet with the SAME azimuth label c.  Hence Delta-gamma in eq. (1) is
  ``c - gamma``: the channel's azimuth (the same in both segment frames, rolling adds
  no twist) minus the bend direction, 0 = the channel on the inner side.

A second construction (mirror image of the proximal cap in the tangent plane) is
checked against the rolled pose.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.kinematics import passage_length
from planner.robot import PROTOTYPE

TOL = 1e-12  # m, the acceptance tolerance of issue 2
MAX_BEND = PROTOTYPE.bend_limit_max


def _skew(w):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def roll_distal_body(bend, direction, radius, steps=120):
    """Roll the distal cap on the fixed proximal cap (vectorised over samples).

    Returns (R (..., 3, 3) body rotation, C2 (..., 3) distal sphere centre, C1)."""
    bend, direction, radius = np.broadcast_arrays(np.asarray(bend, float),
                                                  np.asarray(direction, float),
                                                  np.asarray(radius, float))
    shape = bend.shape
    omega = np.stack([-np.sin(direction), np.cos(direction), np.zeros(shape)], -1)
    W = _skew(omega)
    C1 = np.zeros(shape + (3,))
    C1[..., 2] = -radius
    C2 = np.zeros(shape + (3,))
    C2[..., 2] = radius
    R = np.broadcast_to(np.eye(3), shape + (3, 3)).copy()
    h = (bend / steps)[..., None]

    def f(R, C2):
        d = C2 - C1
        M = C1 + radius[..., None] * d / np.linalg.norm(d, axis=-1, keepdims=True)
        return W @ R, np.cross(omega, C2 - M)

    for _ in range(steps):
        k1 = f(R, C2)
        k2 = f(R + 0.5 * h[..., None] * k1[0], C2 + 0.5 * h * k1[1])
        k3 = f(R + 0.5 * h[..., None] * k2[0], C2 + 0.5 * h * k2[1])
        k4 = f(R + h[..., None] * k3[0], C2 + h * k3[1])
        R = R + h[..., None] / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        C2 = C2 + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return R, C2, C1


def outlet_distance(bend, direction, azimuth, psi, radius, steps=120):
    """Euclidean distance between twin outlets after rolling, m (vectorised)."""
    R, C2, C1 = roll_distal_body(bend, direction, radius, steps)
    azimuth, psi, radius = np.broadcast_arrays(np.asarray(azimuth, float),
                                               np.asarray(psi, float),
                                               np.asarray(radius, float))
    u = np.stack([np.sin(psi) * np.cos(azimuth), np.sin(psi) * np.sin(azimuth),
                  np.cos(psi)], -1)
    v = u * np.array([1.0, 1.0, -1.0])           # distal cap faces back along its axis
    p_prox = C1 + radius[..., None] * u
    p_dist = C2 + radius[..., None] * np.einsum("...ij,...j->...i", R, v)
    return np.linalg.norm(p_dist - p_prox, axis=-1), R, C2, C1


def _random_inputs(rng, m):
    bend = rng.uniform(0.0, MAX_BEND, m)
    direction = rng.uniform(0.0, 2 * math.pi, m)
    azimuth = rng.uniform(0.0, 2 * math.pi, m)
    psi = rng.uniform(math.radians(1.0), math.radians(30.0), m)
    radius = rng.uniform(0.005, 0.1, m)
    return bend, direction, azimuth, psi, radius


def test_rolled_pose_is_a_valid_rolling_contact():
    """The integrated roll keeps the caps tangent, the body rigid, and tilts the axis by
    exactly theta towards gamma (checks of the construction itself)."""
    rng = np.random.default_rng(20261214)
    bend, direction, _, _, radius = _random_inputs(rng, 500)
    R, C2, C1 = roll_distal_body(bend, direction, radius)
    dist = np.linalg.norm(C2 - C1, axis=-1)
    np.testing.assert_allclose(dist, 2 * radius, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R,
                               np.broadcast_to(np.eye(3), R.shape), atol=1e-13)
    axis = R[..., :, 2]
    want = np.stack([np.sin(bend) * np.cos(direction), np.sin(bend) * np.sin(direction),
                     np.cos(bend)], -1)
    np.testing.assert_allclose(axis, want, atol=1e-13)
    # no-slip: equal arc lengths from each pole to the contact point (equal radii)
    M = C1 + radius[..., None] * (C2 - C1) / dist[..., None]
    prox_pole = np.zeros_like(M)
    dist_pole = C2 - radius[..., None] * axis
    arc_prox = 2 * radius * np.arcsin(np.linalg.norm(M - prox_pole, axis=-1) / (2 * radius))
    arc_dist = 2 * radius * np.arcsin(np.linalg.norm(M - dist_pole, axis=-1) / (2 * radius))
    np.testing.assert_allclose(arc_prox, arc_dist, atol=1e-13)
    np.testing.assert_allclose(arc_prox, radius * bend / 2, atol=1e-13)


def test_passage_length_matches_rolled_caps_seeded_sweep():
    """5000 seeded random joints within the 15 deg limit: eq. (1) == measured, 1e-12 m."""
    rng = np.random.default_rng(7)
    bend, direction, azimuth, psi, radius = _random_inputs(rng, 5000)
    measured, *_ = outlet_distance(bend, direction, azimuth, psi, radius)
    formula = passage_length(bend, azimuth - direction, psi, radius)
    err = np.abs(formula - measured)
    assert err.max() < TOL, f"max |eq1 - 3D| = {err.max():.3e} m"


@settings(max_examples=150, deadline=None, derandomize=True)
@given(bend=st.floats(0.0, MAX_BEND),
       direction=st.floats(0.0, 2 * math.pi),
       azimuth=st.floats(0.0, 2 * math.pi),
       kind=st.sampled_from(["tendon", "fjm"]))
def test_passage_length_matches_rolled_caps_prototype(bend, direction, azimuth, kind):
    """Hypothesis (derandomised): the prototype's alpha/beta and r, any bend direction."""
    psi = PROTOTYPE.tendon_polar if kind == "tendon" else PROTOTYPE.fjm_polar
    r = PROTOTYPE.cap_radius
    measured, *_ = outlet_distance(bend, direction, azimuth, psi, r)
    formula = passage_length(bend, azimuth - direction, psi, r)
    assert abs(float(formula) - float(measured)) < TOL


def test_rolled_pose_is_mirror_image_in_tangent_plane():
    """Second construction: the distal outlet is the mirror image of the proximal outlet
    in the tangent plane through the contact point (normal = line of centres)."""
    rng = np.random.default_rng(11)
    bend, direction, azimuth, psi, radius = _random_inputs(rng, 500)
    _, R, C2, C1 = outlet_distance(bend, direction, azimuth, psi, radius)
    nrm = (C2 - C1) / np.linalg.norm(C2 - C1, axis=-1, keepdims=True)
    M = 0.5 * (C1 + C2)
    u = np.stack([np.sin(psi) * np.cos(azimuth), np.sin(psi) * np.sin(azimuth),
                  np.cos(psi)], -1)
    p_prox = C1 + radius[..., None] * u
    mirrored = p_prox - 2 * np.sum((p_prox - M) * nrm, -1, keepdims=True) * nrm
    v = u * np.array([1.0, 1.0, -1.0])
    p_dist = C2 + radius[..., None] * np.einsum("...ij,...j->...i", R, v)
    np.testing.assert_allclose(p_dist, mirrored, atol=1e-13)
    # and the line of centres is the bisector: at theta/2 from the axis
    np.testing.assert_allclose(np.arccos(np.clip(nrm[..., 2], -1, 1)), bend / 2, atol=1e-7)


def test_twist_is_azimuth_minus_direction_not_the_reverse():
    """With the channel on the inner side (c = gamma) the outlets approach each other;
    Delta-gamma = gamma - c would give the same (eq. 1 is even in Delta-gamma) -- but
    Delta-gamma = c + gamma would not: pin the meaning with an asymmetric case."""
    bend, direction, azimuth = math.radians(15), math.radians(70), math.radians(80)
    psi, r = PROTOTYPE.tendon_polar, PROTOTYPE.cap_radius
    measured, *_ = outlet_distance(bend, direction, azimuth, psi, r)
    assert abs(passage_length(bend, azimuth - direction, psi, r) - measured) < TOL
    assert abs(passage_length(bend, azimuth + direction, psi, r) - measured) > 1e-4
    assert measured < 2 * r * (1 - math.cos(psi))  # inner side shortens
