"""Kinematics of the rolling-cap chain: eq. (1) passage lengths and forward kinematics.

Conventions (frames, signs, joint indexing) are those of ``docs/conventions.md``;
everything is SI (m, rad).  Summary:

* A joint's bend is a magnitude ``theta >= 0`` (``bend``) and a direction ``gamma``
  (``direction``, azimuth in the proximal segment frame, measured from ``e1``
  about ``e3``).  The distal frame is the proximal frame rotated by ``theta`` about
  ``k = -sin(gamma) e1 + cos(gamma) e2``, i.e. the axis ``e3`` tilts towards
  ``cos(gamma) e1 + sin(gamma) e2``.  The bend vector is
  ``b = theta (cos gamma, sin gamma)`` (smooth at ``theta = 0``).
* Segment ends are spherical caps of radius ``r`` (centre on the axis, ``r``
  behind the pole).  Two neighbouring caps roll on each other: the sphere centres
  are ``2r`` apart along the bisector ``n`` of the two axes and the configuration
  is mirror-symmetric about the tangent plane through the contact point.
* Eq. (1) of the paper, the straight distance between twin channel outlets (polar
  angle ``psi`` on each cap, azimuth ``c`` in each segment's own frame), with
  ``twist = c - gamma`` (``0`` = inner side of the bend):

      l = 2r (1 - cos(psi)/cos(phi) cos(phi - theta/2)),  phi = atan(tan(psi) cos(twist))
        = 2r (1 - cos(psi) cos(theta/2) - sin(psi) sin(theta/2) cos(twist))
        = 4r (sin^2((psi - theta/2)/2) + sin(psi) sin(theta/2) sin^2(twist/2))

  The last form (used here) has no cancellation near ``theta = 0`` and is
  manifestly ``>= 0`` for ``0 <= theta``, ``0 < psi < pi/2``.
* Chain indexing: ``n`` joints and ``n`` path slots; joint ``k`` sits at the
  proximal end of slot ``k`` (joint 0 between the entry/base and slot 0).  The
  proximal pole of slot 0 is the entry position.  Within a slot the segment runs
  from its proximal pole ``P_k`` to its distal pole ``D_k = P_k + L e3``; joint
  ``k+1`` then adds the rolling-cap gap ``2r(1 - cos(theta/2))`` along the bisector:
  ``P_{k+1} = D_k + gap * n``.

``FKResult.points`` are the on-axis joint points ``P_0 (= entry), P_1, ..., P_{n-1}``
and the tip ``D_{n-1}`` (the capsule chain through them approximates the body to
within the small gap sag); the caps' actual contact points, which sit
``r sin(theta/2)`` off the axis on the inner side of each bend (up to 6 mm at 15 deg
for the prototype), are ``FKResult.contacts``.

Functions named ``casadi_*`` build the same quantities as CasADi expressions from
bend vectors (SX or MX), smooth at zero bend (Taylor series in ``theta^2``), for the
optimiser; everything else is numpy and vectorised with broadcasting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .robot import RobotSpec

__all__ = [
    "FKResult",
    "passage_length",
    "passage_length_paper_form",
    "effective_polar",
    "channel_twists",
    "channel_lengths",
    "chain_channel_lengths",
    "eq2_tendon_inner",
    "eq2_tendon_outer",
    "eq2_tendon_side",
    "eq2_fjm_inner",
    "eq2_fjm_outer",
    "eq2_fjm_polar",
    "eq2_lengths",
    "joint_gap",
    "joint_rotation",
    "joint_offset",
    "bisector",
    "to_bend_vector",
    "from_bend_vector",
    "signed_to_bends",
    "forward_kinematics",
    "planar_forward_kinematics",
    "bends_from_frames",
    "casadi_joint_rotation",
    "casadi_joint_offset",
    "casadi_passage_length",
    "casadi_forward_kinematics",
]

_TWO_PI = 2.0 * math.pi
#: bends_from_frames treats smaller bends (rad) as straight (direction 0)
BEND_SNAP = 1e-12


# ---------------------------------------------------------------------------
# Eq. (1): passage length between twin channel outlets
# ---------------------------------------------------------------------------
def passage_length(bend, twist, psi, radius):
    """Eq. (1): straight distance between twin channel outlets of one rolling-cap joint.

    Parameters (all broadcast against each other, numpy arrays or scalars)
    ----------
    bend : joint bend magnitude theta, rad (>= 0; a negative value is the same as
        ``|theta|`` with ``twist + pi``).
    twist : Delta-gamma = channel azimuth - bend direction, rad (0 = inner side of the
        bend, the channel shortens; pi = outer side, it lengthens).
    psi : polar angle of the outlet on the cap, rad (alpha for tendons, beta for FJMs).
    radius : cap radius r, m.

    Returns
    -------
    l : broadcast shape, m.  ``2r (1 - cos psi cos(theta/2) - sin psi sin(theta/2)
    cos(twist))``, evaluated as ``4r (sin^2((psi - theta/2)/2) + sin psi sin(theta/2)
    sin^2(twist/2))`` (identical to the paper's form, see
    :func:`passage_length_paper_form`; no cancellation at small bends).
    """
    bend = np.asarray(bend, dtype=float)
    twist = np.asarray(twist, dtype=float)
    psi = np.asarray(psi, dtype=float)
    half = 0.5 * bend
    return 4.0 * np.asarray(radius, dtype=float) * (
        np.sin(0.5 * (psi - half)) ** 2 + np.sin(psi) * np.sin(half) * np.sin(0.5 * twist) ** 2)


def passage_length_paper_form(bend, twist, psi, radius):
    """Eq. (1) exactly as printed: ``2r (1 - cos psi / cos phi * cos(phi - theta/2))``
    with ``phi = atan(tan psi cos twist)``.  Same arguments/units as
    :func:`passage_length`; kept for checking the algebra (it loses a few digits of
    relative accuracy at small bends through cancellation)."""
    bend = np.asarray(bend, dtype=float)
    psi = np.asarray(psi, dtype=float)
    phi = effective_polar(psi, twist)
    return 2.0 * np.asarray(radius, dtype=float) * (
        1.0 - np.cos(psi) / np.cos(phi) * np.cos(phi - 0.5 * bend))


def effective_polar(psi, twist):
    """Eq. (1)'s ``phi = atan(tan psi cos twist)``, rad: the polar angle of the outlet's
    projection onto the bending plane (the plane through the axis and the bend
    direction).  Broadcasts; ``psi``, ``twist`` in rad."""
    return np.arctan(np.tan(np.asarray(psi, dtype=float)) * np.cos(np.asarray(twist,
                                                                                dtype=float)))


def _channel_spec(spec: RobotSpec, kind: str):
    if kind == "tendon":
        return spec.tendon_polar, np.asarray(spec.tendon_azimuths, dtype=float)
    if kind == "fjm":
        return spec.fjm_polar, np.asarray(spec.fjm_azimuths, dtype=float)
    raise ValueError(f"channel kind must be 'tendon' or 'fjm', not {kind!r}")


def channel_twists(spec: RobotSpec, directions, kind: str = "tendon"):
    """Delta-gamma of every channel at every joint, rad, wrapped to [0, 2 pi).

    ``directions`` (..., n) rad -> (..., n, n_channels): channel azimuth minus the
    joint's bend direction (``kind`` 'tendon' or 'fjm' picks the azimuths)."""
    _, az = _channel_spec(spec, kind)
    d = np.asarray(directions, dtype=float)
    return _wrap_2pi(az - d[..., None])


def _wrap_2pi(a):
    """Angles (rad) wrapped to [0, 2 pi): ``np.mod`` alone returns exactly 2 pi for tiny
    negative inputs (``mod(-1e-17, 2 pi)`` rounds up to 2 pi)."""
    w = np.mod(a, _TWO_PI)
    return np.where(w >= _TWO_PI, 0.0, w)


def channel_lengths(spec: RobotSpec, bends, directions, kind: str = "tendon"):
    """Per-joint passage length of every channel, eq. (1), m.

    Parameters
    ----------
    spec : robot (cap radius, polar angle and azimuths of the channels).
    bends : (..., n) joint bend magnitudes, rad.
    directions : (..., n) bend directions, rad (broadcast against ``bends``).
    kind : 'tendon' (psi = alpha, ``spec.tendon_azimuths``) or 'fjm'
        (psi = beta, ``spec.fjm_azimuths``).

    Returns
    -------
    (..., n, n_channels) m; ``[..., k, j]`` is the gap channel ``j`` spans at joint
    ``k``.  The length a tendon/FJM needs through the chain beyond its straight
    in-segment length is the sum over joints (:func:`chain_channel_lengths`).
    """
    psi, az = _channel_spec(spec, kind)
    b = np.asarray(bends, dtype=float)
    d = np.asarray(directions, dtype=float)
    b, d = np.broadcast_arrays(b, d)
    return passage_length(b[..., None], az - d[..., None], psi, spec.cap_radius)


def chain_channel_lengths(spec: RobotSpec, bends, directions, kind: str = "tendon"):
    """Total passage length of every channel through a chain, m: (..., n_channels).

    Sum over the joints of :func:`channel_lengths` (same arguments).  For a straight
    chain of ``n`` joints this is ``n * 2r (1 - cos psi)``."""
    return channel_lengths(spec, bends, directions, kind).sum(axis=-2)


# ---------------------------------------------------------------------------
# Eq. (2): special cases, DERIVED from eq. (1) (see docs/conventions.md, "Eq. (2)")
# ---------------------------------------------------------------------------
def eq2_tendon_inner(bend, alpha, radius):
    """Tendon on the inner side of the bend (paper: right tendon l_tr, twist 0), m.

    ``l(theta, 0, alpha) = 2r (1 - cos(alpha - theta/2))`` (printed form is right).
    Broadcasts; rad, m."""
    return 4.0 * np.asarray(radius, float) * np.sin(0.5 * (np.asarray(alpha, float)
                                                           - 0.5 * np.asarray(bend, float))) ** 2


def eq2_tendon_outer(bend, alpha, radius):
    """Tendon on the outer side (paper: left tendon l_tl, twist pi), m.

    ``l(theta, pi, alpha) = 2r (1 - cos(alpha + theta/2))`` (printed form is right)."""
    return 4.0 * np.asarray(radius, float) * np.sin(0.5 * (np.asarray(alpha, float)
                                                           + 0.5 * np.asarray(bend, float))) ** 2


def eq2_tendon_side(bend, alpha, radius):
    """Tendon at 90 deg to the bend (paper: side tendon l_ts, twist pi/2), m.

    ``l(theta, pi/2, alpha) = 2r (1 - cos alpha cos(theta/2))`` (printed form is right;
    the side tendon lengthens, by ``r cos(alpha) theta^2 / 4`` to second order)."""
    alpha = np.asarray(alpha, float)
    half = 0.5 * np.asarray(bend, float)
    # 1 - cos a cos h = 2 sin^2((a-h)/2) + sin a sin h  (no cancellation)
    return 2.0 * np.asarray(radius, float) * (2.0 * np.sin(0.5 * (alpha - half)) ** 2
                                              + np.sin(alpha) * np.sin(half))


def eq2_fjm_polar(beta, twist=0.25 * math.pi):
    """The corrected ``beta' = atan(tan(beta) cos(twist))`` of eq. (2), rad; for the FJMs
    at twist pi/4 this is ``atan(tan(beta) / sqrt 2)`` (the paper prints
    ``atan(1/sqrt2 cos beta)``, which is wrong)."""
    return effective_polar(beta, twist)


def eq2_fjm_inner(bend, beta, radius):
    """FJM channel at twist pi/4 (45 deg from the inner tendon), m.

    ``l(theta, pi/4, beta) = 2r (1 - cos beta / cos beta' cos(beta' - theta/2))`` with
    ``beta' = atan(tan beta / sqrt 2)``; equivalently ``2r (1 - cos beta cos(theta/2)
    - sin(beta) sin(theta/2) / sqrt 2)``.  This is the channel that shortens; the
    paper prints this closed form as l_mr but labels its argument 3 pi/4."""
    beta = np.asarray(beta, float)
    bp = eq2_fjm_polar(beta)
    return 2.0 * np.asarray(radius, float) * (
        1.0 - np.cos(beta) / np.cos(bp) * np.cos(bp - 0.5 * np.asarray(bend, float)))


def eq2_fjm_outer(bend, beta, radius):
    """FJM channel at twist 3 pi/4 (45 deg from the outer tendon), m.

    ``l(theta, 3 pi/4, beta) = 2r (1 - cos beta / cos beta' cos(beta' + theta/2))``,
    ``beta' = atan(tan beta / sqrt 2)``.  It lengthens; the paper prints this closed
    form as l_ml but labels its argument pi/4."""
    beta = np.asarray(beta, float)
    bp = eq2_fjm_polar(beta)
    return 2.0 * np.asarray(radius, float) * (
        1.0 - np.cos(beta) / np.cos(bp) * np.cos(bp + 0.5 * np.asarray(bend, float)))


def eq2_lengths(spec: RobotSpec, bend) -> dict:
    """All eq. (2) special cases for the robot ``spec`` at bend ``theta`` (rad), m.

    Keys follow the paper's labels with the right tendon on the inner side
    (twist 0): ``tr`` (0), ``ts`` (pi/2), ``tl`` (pi), ``mr`` (pi/4, the FJM next
    to the right tendon), ``ml`` (3 pi/4).  Each value has the shape of ``bend``."""
    r = spec.cap_radius
    return {
        "tr": eq2_tendon_inner(bend, spec.tendon_polar, r),
        "ts": eq2_tendon_side(bend, spec.tendon_polar, r),
        "tl": eq2_tendon_outer(bend, spec.tendon_polar, r),
        "mr": eq2_fjm_inner(bend, spec.fjm_polar, r),
        "ml": eq2_fjm_outer(bend, spec.fjm_polar, r),
    }


# ---------------------------------------------------------------------------
# Joint geometry (numpy)
# ---------------------------------------------------------------------------
def joint_gap(spec: RobotSpec | float, bend):
    """Rolling-cap extension of one joint, m: ``2r (1 - cos(theta/2))`` (= ``4r sin^2
    (theta/4)``), the distance from the proximal segment's distal pole to the distal
    segment's proximal pole, along the bisector of the two axes.

    ``spec`` is a :class:`RobotSpec` or the cap radius in m; ``bend`` rad, any shape."""
    r = spec.cap_radius if isinstance(spec, RobotSpec) else float(spec)
    return 4.0 * r * np.sin(0.25 * np.asarray(bend, dtype=float)) ** 2


def _joint_trig(bend, direction):
    """Shared trigonometry of a joint: (ct, st, vt = 1 - cos t, sh, ch, cg, sg)."""
    t, g = np.broadcast_arrays(np.asarray(bend, float), np.asarray(direction, float))
    h = 0.5 * t
    sh, ch = np.sin(h), np.cos(h)
    vt = 2.0 * sh * sh                     # 1 - cos t without cancellation
    return 1.0 - vt, 2.0 * sh * ch, vt, sh, ch, np.cos(g), np.sin(g)


def _rotation_from_trig(ct, st, vt, cg, sg):
    R = np.empty(ct.shape + (3, 3))
    R[..., 0, 0] = ct + vt * sg * sg
    R[..., 0, 1] = -vt * sg * cg
    R[..., 0, 2] = st * cg
    R[..., 1, 0] = R[..., 0, 1]
    R[..., 1, 1] = ct + vt * cg * cg
    R[..., 1, 2] = st * sg
    R[..., 2, 0] = -st * cg
    R[..., 2, 1] = -st * sg
    R[..., 2, 2] = ct
    return R


def joint_rotation(bend, direction):
    """Rotation of a joint in its proximal frame: (..., 3, 3).

    Rodrigues' formula ``cos t I + sin t [k]x + (1 - cos t) k k^T`` for the rotation by
    ``bend`` t (rad) about the unit axis ``k = (-sin g, cos g, 0)``, g = ``direction``
    (rad): the distal axis is ``(sin t cos g, sin t sin g, cos t)``.  Broadcasts."""
    ct, st, vt, _, _, cg, sg = _joint_trig(bend, direction)
    return _rotation_from_trig(ct, st, vt, cg, sg)


def bisector(bend, direction):
    """Unit bisector ``n`` of the proximal and distal axes in the proximal frame:
    ``(sin(t/2) cos g, sin(t/2) sin g, cos(t/2))``, (..., 3).  The sphere centres and
    the contact point lie on this line (rad in)."""
    t, g = np.broadcast_arrays(np.asarray(bend, float), np.asarray(direction, float))
    h = 0.5 * t
    return np.stack([np.sin(h) * np.cos(g), np.sin(h) * np.sin(g), np.cos(h)], axis=-1)


def joint_offset(bend, direction, radius):
    """Rolling-cap translation of a joint in its proximal frame, (..., 3) m: from the
    proximal segment's distal pole to the distal segment's proximal pole,
    ``2r (1 - cos(t/2)) * bisector(t, g)``.  ``radius`` is the cap radius r, m."""
    _, _, _, sh, ch, cg, sg = _joint_trig(bend, direction)
    return _offset_from_trig(sh, ch, cg, sg, np.asarray(radius, dtype=float))


def _offset_from_trig(sh, ch, cg, sg, r):
    gap = 2.0 * r * sh * sh / (1.0 + ch)          # 2r (1 - cos(t/2))
    return np.stack([gap * sh * cg, gap * sh * sg, gap * ch], axis=-1)


def to_bend_vector(bend, direction):
    """Bend vector ``b = theta (cos gamma, sin gamma)``, (..., 2) rad from broadcast
    ``bend`` (rad) and ``direction`` (rad)."""
    t, g = np.broadcast_arrays(np.asarray(bend, float), np.asarray(direction, float))
    return np.stack([t * np.cos(g), t * np.sin(g)], axis=-1)


def from_bend_vector(b):
    """Inverse of :func:`to_bend_vector`: ``b`` (..., 2) rad -> (bend (...,) >= 0,
    direction (...,) in [0, 2 pi)); direction is 0 where the bend is 0."""
    b = np.asarray(b, dtype=float)
    bend = np.hypot(b[..., 0], b[..., 1])
    direction = np.where(bend > 0, _wrap_2pi(np.arctan2(b[..., 1], b[..., 0])), 0.0)
    return bend, direction


def signed_to_bends(signed_bends):
    """2D signed bends (rad, > 0 = left turn) -> (bends ``|k|``, directions 0 or pi).

    Per docs/conventions.md ("2D special case"), with ``e1`` the left normal."""
    k = np.asarray(signed_bends, dtype=float)
    return np.abs(k), np.where(k < 0, math.pi, 0.0)


# ---------------------------------------------------------------------------
# Forward kinematics (numpy)
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class FKResult:
    """Forward kinematics of a chain of ``n`` joints/slots (all m, world frame).

    Attributes (``...`` = any leading batch shape of the inputs)
    ----------
    points : (..., n+1, 3) on-axis joint points: ``points[k]`` (k < n) is the
        proximal pole of slot ``k`` (``points[0]`` = the entry position),
        ``points[n]`` is the tip (distal pole of the last slot).
    frames : (..., n+1, 3, 3) rotation matrices (columns e1, e2, e3 in the world):
        ``frames[0]`` is the entry/base frame, ``frames[k+1]`` the frame of slot
        ``k``; ``frames[n]`` is the tip frame.  ``frames[k]`` is the proximal frame
        of joint ``k``.
    poles : (..., n, 2, 3) proximal and distal end pole of each slot segment.
    contacts : (..., n, 3) the caps' contact point at each joint (off the axis by
        ``r sin(theta/2)`` towards the bend direction).
    """

    points: np.ndarray
    frames: np.ndarray
    poles: np.ndarray
    contacts: np.ndarray

    @property
    def tip(self) -> np.ndarray:
        """(..., 3) tip position, m."""
        return self.points[..., -1, :]

    @property
    def tip_direction(self) -> np.ndarray:
        """(..., 3) unit axis of the last segment."""
        return self.frames[..., -1, :, 2]

    @property
    def n(self) -> int:
        return self.poles.shape[-3]


def _prefix_products(J):
    """Ordered prefix products ``J[0] @ ... @ J[i]`` along axis -3 (Hillis-Steele scan:
    ceil(log2 n) batched matmuls instead of n Python-level ones)."""
    P = np.array(J, dtype=float, copy=True)
    n = P.shape[-3]
    s = 1
    while s < n:
        P[..., s:, :, :] = P[..., :-s, :, :] @ P[..., s:, :, :]
        s *= 2
    return P


def _check_rotation(R, name="entry_rotation"):
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {R.shape}")
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
    det = np.linalg.det(R) if R.size else np.zeros(R.shape[:-2])   # 10x cheaper than cross
    if not err < 1e-9 or np.any(det < 0):
        raise ValueError(f"{name} is not a rotation matrix (|R^T R - I| = {err:.2e} or "
                         "det < 0); columns must be the orthonormal e1, e2, e3")
    return R


def forward_kinematics(spec: RobotSpec, bends, directions, entry_position=(0.0, 0.0, 0.0),
                       entry_rotation=None, *, entry: str = "slot") -> FKResult:
    """3D forward kinematics of the rolling-cap chain (docs/conventions.md).

    Parameters
    ----------
    spec : robot (segment_length L, cap_radius r).
    bends : (..., n) joint bend magnitudes theta_k, rad (joint k at the proximal end
        of slot k).  ``n`` need not equal ``spec.segment_count`` (path slots).
    directions : (..., n) bend directions gamma_k, rad, in the proximal frame of each
        joint (broadcast against ``bends``).
    entry_position : (..., 3) m, proximal pole of slot 0.
    entry_rotation : (..., 3, 3) base frame (columns e1 = azimuth-0 reference,
        e2, e3 = entry direction); identity if None.
    entry : what ``entry_position`` is.  ``"slot"`` (default, docs/conventions.md):
        the proximal pole of slot 0, whatever joint 0's bend.  ``"base"``: the distal
        pole of a virtual base segment along the entry direction, so joint 0's
        rolling-cap gap is added in front of slot 0 (``P_0 = entry + F_0
        joint_offset(theta_0, gamma_0)``, <= 0.79 mm for the prototype at 15 deg).

    Returns
    -------
    :class:`FKResult` (points (..., n+1, 3), frames (..., n+1, 3, 3),
    poles (..., n, 2, 3), contacts (..., n, 3)).

    Recurrence: ``F_{k+1} = F_k J(theta_k, gamma_k)``; ``P_0`` = entry;
    ``P_{k+1} = P_k + F_{k+1} (L e3 + joint_offset(theta_{k+1}, gamma_{k+1}))``;
    tip ``= P_{n-1} + L F_n e3``.  Vectorised over joints (prefix scan) and batches.
    """
    t, g = np.broadcast_arrays(np.asarray(bends, float), np.asarray(directions, float))
    if t.ndim < 1:
        raise ValueError("bends must have at least one dimension (n joints)")
    n = t.shape[-1]
    R0 = np.eye(3) if entry_rotation is None else _check_rotation(entry_rotation)
    p0 = np.asarray(entry_position, dtype=float)
    if p0.shape[-1:] != (3,):
        raise ValueError(f"entry_position must have shape (..., 3), got {p0.shape}")
    L = spec.segment_length
    r = spec.cap_radius

    ct, st, vt, sh, ch, cg, sg = _joint_trig(t, g)
    J = _rotation_from_trig(ct, st, vt, cg, sg)                # (..., n, 3, 3)
    if entry == "base":
        p0 = p0 + np.einsum("...ij,...j->...i", R0, _offset_from_trig(
            sh[..., 0], ch[..., 0], cg[..., 0], sg[..., 0], r))
    elif entry != "slot":
        raise ValueError(f"entry must be 'slot' or 'base', not {entry!r}")
    slot = R0[..., None, :, :] @ _prefix_products(J)          # (..., n, 3, 3) frames of slots
    R0b = np.broadcast_to(R0, slot.shape[:-3] + (3, 3))
    frames = np.concatenate([R0b[..., None, :, :], slot], axis=-3)

    local = np.zeros(slot.shape[:-2] + (3,))
    local[..., 2] = L
    if n > 1:
        local[..., :-1, :] += _offset_from_trig(sh[..., 1:], ch[..., 1:], cg[..., 1:],
                                                sg[..., 1:], r)
    steps = np.einsum("...ij,...j->...i", slot, local)       # (..., n, 3)
    p0b = np.broadcast_to(p0, steps.shape[:-2] + (3,))
    points = np.concatenate([p0b[..., None, :], p0b[..., None, :] + np.cumsum(steps, axis=-2)],
                            axis=-2)
    prox = points[..., :-1, :]
    dist = prox + L * slot[..., :, 2]
    poles = np.stack([prox, dist], axis=-2)
    # contact of joint k: M = P_k + r (e3_slot_k - n_k), n_k = F_k bisector (world)
    nb = np.einsum("...ij,...j->...i", frames[..., :-1, :, :],
                   np.stack([sh * cg, sh * sg, ch], axis=-1))
    contacts = prox + r * (slot[..., :, 2] - nb)
    return FKResult(points=points, frames=frames, poles=poles, contacts=contacts)


def planar_forward_kinematics(spec: RobotSpec, signed_bends, entry_xy=(0.0, 0.0),
                              entry_heading=0.0, *, entry: str = "slot") -> FKResult:
    """2D special case of :func:`forward_kinematics` in the world x-y plane (z = 0).

    Parameters
    ----------
    signed_bends : (..., n) signed joint bends kappa_k, rad (> 0 = left turn,
        counter-clockwise about +z).
    entry_xy : (..., 2) m, entry position; entry_heading : (...) rad, angle of the
        entry direction from +x.
    entry : ``"slot"`` or ``"base"``, as in :func:`forward_kinematics`.

    Returns the same :class:`FKResult` as the 3D function with base frame
    ``e1 = z x d`` (left normal), ``e2 = +z``, ``e3 = d`` and directions 0 / pi,
    computed in closed form (headings are cumulative sums of the signed bends).
    """
    k = np.asarray(signed_bends, dtype=float)
    if k.ndim < 1:
        raise ValueError("signed_bends must have at least one dimension (n joints)")
    h0 = np.asarray(entry_heading, dtype=float)
    xy0 = np.asarray(entry_xy, dtype=float)
    batch = np.broadcast_shapes(k.shape[:-1], h0.shape, xy0.shape[:-1])
    k = np.broadcast_to(k, batch + k.shape[-1:])
    h0 = np.broadcast_to(h0, batch)
    n = k.shape[-1]
    L = spec.segment_length
    r = spec.cap_radius
    head = h0[..., None] + np.cumsum(k, axis=-1)                         # slot headings
    head_all = np.concatenate([h0[..., None], head], axis=-1)            # frames' headings
    # step of slot k: L d_k + gap(kappa_{k+1}) * (cos, sin)(h_k + kappa_{k+1}/2)
    sx = L * np.cos(head)
    sy = L * np.sin(head)
    if n > 1:
        gap = joint_gap(r, k[..., 1:])
        mid = head[..., :-1] + 0.5 * k[..., 1:]
        sx[..., :-1] += gap * np.cos(mid)
        sy[..., :-1] += gap * np.sin(mid)
    x0 = np.broadcast_to(xy0[..., 0], batch)
    y0 = np.broadcast_to(xy0[..., 1], batch)
    if entry == "base":
        gap0 = joint_gap(r, k[..., 0])
        x0 = x0 + gap0 * np.cos(h0 + 0.5 * k[..., 0])
        y0 = y0 + gap0 * np.sin(h0 + 0.5 * k[..., 0])
    elif entry != "slot":
        raise ValueError(f"entry must be 'slot' or 'base', not {entry!r}")
    px = np.concatenate([x0[..., None], x0[..., None] + np.cumsum(sx, axis=-1)], axis=-1)
    py = np.concatenate([y0[..., None], y0[..., None] + np.cumsum(sy, axis=-1)], axis=-1)
    points = np.stack([px, py, np.zeros_like(px)], axis=-1)
    c, s = np.cos(head_all), np.sin(head_all)
    frames = np.zeros(head_all.shape + (3, 3))
    frames[..., 0, 0] = -s
    frames[..., 1, 0] = c
    frames[..., 2, 1] = 1.0
    frames[..., 0, 2] = c
    frames[..., 1, 2] = s
    prox = points[..., :-1, :]
    d = frames[..., 1:, :, 2]
    poles = np.stack([prox, prox + L * d], axis=-2)
    mid_in = head_all[..., :-1] + 0.5 * k                                # joint k bisector
    nb = np.stack([np.cos(mid_in), np.sin(mid_in), np.zeros_like(mid_in)], axis=-1)
    contacts = prox + r * (d - nb)
    return FKResult(points=points, frames=frames, poles=poles, contacts=contacts)


def bends_from_frames(frames):
    """Inverse of the joint rotations: frames (..., n+1, 3, 3) -> (bends (..., n) rad,
    directions (..., n) rad in [0, 2 pi)).

    For ``Q = F_k^T F_{k+1}``: ``theta = atan2(|(Q13, Q23)|, Q33)``,
    ``gamma = atan2(Q23, Q13)``.  Bends below ``BEND_SNAP`` (1e-12 rad, rounding
    noise) are returned as exactly 0 with direction 0.  Any twist of ``Q``
    about ``e3`` (absent in a rolling-cap chain) is ignored."""
    F = np.asarray(frames, dtype=float)
    if F.ndim < 3 or F.shape[-2:] != (3, 3) or F.shape[-3] < 1:
        raise ValueError(f"frames must have shape (..., n+1, 3, 3), got {F.shape}")
    # third column of Q = F_k^T (F_{k+1} e3)
    q = np.einsum("...ji,...j->...i", F[..., :-1, :, :], F[..., 1:, :, 2])
    bend = np.arctan2(np.hypot(q[..., 0], q[..., 1]), q[..., 2])
    _, direction = from_bend_vector(q[..., :2])
    # rounding noise of a straight joint (~1e-16 rad) carries no direction: snap to 0
    straight = bend < BEND_SNAP
    return np.where(straight, 0.0, bend), np.where(straight, 0.0, direction)


# ---------------------------------------------------------------------------
# CasADi building blocks (bend-vector parametrisation, smooth at zero bend)
# ---------------------------------------------------------------------------
#: below this theta^2 the Taylor series is used (theta < 0.5 rad = 28.6 deg); the
#: truncation error of 9 terms there is below 1e-19.
_SERIES_S_MAX = 0.25
_N_TERMS = 9
_SINC_COEFFS = [(-1) ** i / math.factorial(2 * i + 1) for i in range(_N_TERMS)]   # sin t / t
_COSC_COEFFS = [(-1) ** i / math.factorial(2 * i + 2) for i in range(_N_TERMS)]   # (1-cos t)/t^2


def _ca_series_or_exact(s, coeffs, exact):
    """f(theta) as a function of s = theta^2: Taylor polynomial for s < _SERIES_S_MAX,
    ``exact(theta)`` above, with the exact branch evaluated at a safe argument so no
    branch (value or derivative) is ever NaN."""
    import casadi as ca
    poly = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        poly = poly * s + c
    t_safe = ca.sqrt(ca.fmax(s, _SERIES_S_MAX))
    return ca.if_else(s < _SERIES_S_MAX, poly, exact(t_safe))


def _ca_sinc(s):
    import casadi as ca
    return _ca_series_or_exact(s, _SINC_COEFFS, lambda t: ca.sin(t) / t)


def _ca_cosc(s):
    import casadi as ca
    return _ca_series_or_exact(s, _COSC_COEFFS, lambda t: (1.0 - ca.cos(t)) / (t * t))


def casadi_joint_rotation(bx, by):
    """Joint rotation from the bend vector ``b = (bx, by) = theta (cos g, sin g)`` (rad),
    as a 3x3 CasADi expression (SX/MX in, same out): Rodrigues
    ``I + A(s) [w]x + B(s) [w]x^2`` with ``w = (-by, bx, 0)``, ``s = |b|^2``,
    ``A = sin t / t``, ``B = (1 - cos t)/t^2`` as Taylor series in ``s`` near zero (no
    sqrt at zero bend, so the Jacobian is finite there).  Equals
    :func:`joint_rotation`."""
    import casadi as ca
    s = bx * bx + by * by
    a = _ca_sinc(s)
    b = _ca_cosc(s)
    wx, wy = -by, bx
    return ca.vertcat(
        ca.horzcat(1 + b * (wx * wx - s), b * wx * wy, a * wy),
        ca.horzcat(b * wx * wy, 1 + b * (wy * wy - s), -a * wx),
        ca.horzcat(-a * wy, a * wx, 1 - b * s),
    )


def casadi_joint_offset(bx, by, radius):
    """Rolling-cap translation of a joint in its proximal frame (3x1 CasADi, m): from the
    proximal segment's distal pole to the distal segment's proximal pole,
    ``2r (1 - cos(t/2)) (sin(t/2) cos g, sin(t/2) sin g, cos(t/2))``, written in the
    bend vector (rad) with series in ``s/4`` so it is smooth at zero.  ``radius`` = r (m).
    Equals :func:`joint_offset`."""
    import casadi as ca
    q = 0.25 * (bx * bx + by * by)          # (theta/2)^2
    one_minus_cos = q * _ca_cosc(q)          # 1 - cos(theta/2)
    half_sinc = 0.5 * _ca_sinc(q)            # sin(theta/2) / theta
    gap = 2.0 * radius * one_minus_cos
    return ca.vertcat(gap * half_sinc * bx, gap * half_sinc * by, gap * (1.0 - one_minus_cos))


def casadi_passage_length(bx, by, azimuth, psi, radius):
    """Eq. (1) in the bend vector (CasADi, m): ``2r (1 - cos psi cos(t/2) - sin psi
    sin(t/2) cos(c - g))`` with ``sin(t/2) cos(c - g) = sinc(t/2)/2 (bx cos c + by sin
    c)``.  ``azimuth`` c and ``psi`` are numbers (rad), ``radius`` r in m."""
    q = 0.25 * (bx * bx + by * by)
    one_minus_cos = q * _ca_cosc(q)
    proj = 0.5 * _ca_sinc(q) * (bx * math.cos(azimuth) + by * math.sin(azimuth))
    return 2.0 * radius * (1.0 - math.cos(psi) * (1.0 - one_minus_cos) - math.sin(psi) * proj)


def casadi_forward_kinematics(spec: RobotSpec, bx, by, entry_position=(0.0, 0.0, 0.0),
                              entry_rotation=None, *, entry: str = "slot"):
    """Symbolic forward kinematics (single shooting): same recurrence as
    :func:`forward_kinematics`.

    ``bx``, ``by``: length-n sequences of scalar CasADi expressions (or n x 1
    vectors) of the bend vectors (rad); ``entry`` as in :func:`forward_kinematics`.
    Returns ``(points, frames)``: ``points`` a 3 x (n+1) CasADi matrix (columns as
    ``FKResult.points``, m), ``frames`` a list of n+1 3x3 expressions (as
    ``FKResult.frames``).  For multiple shooting use
    :func:`casadi_joint_rotation` and :func:`casadi_joint_offset` per step:
    ``F' = F J(b_k)``, ``p' = p + F' (L e3 + offset(b_{k+1}))``."""
    import casadi as ca

    def count(v):
        if isinstance(v, (list, tuple)):
            return len(v)
        return int(v.numel()) if hasattr(v, "numel") else int(np.size(v))   # n x 1 or 1 x n

    n = count(bx)
    if count(by) != n:
        raise ValueError(f"bx and by must have the same length, got {n} and {count(by)}")
    R = ca.DM(np.eye(3) if entry_rotation is None else _check_rotation(entry_rotation))
    p = ca.DM(np.asarray(entry_position, dtype=float).reshape(3, 1))
    L = spec.segment_length
    e3L = ca.DM([0.0, 0.0, L])
    if entry == "base":
        p = p + ca.mtimes(R, casadi_joint_offset(bx[0], by[0], spec.cap_radius))
    elif entry != "slot":
        raise ValueError(f"entry must be 'slot' or 'base', not {entry!r}")
    frames = [R]
    pts = [p]
    for k in range(n):
        R = ca.mtimes(R, casadi_joint_rotation(bx[k], by[k]))
        frames.append(R)
        step = e3L
        if k + 1 < n:
            step = step + casadi_joint_offset(bx[k + 1], by[k + 1], spec.cap_radius)
        p = p + ca.mtimes(R, step)
        pts.append(p)
    return ca.horzcat(*pts), frames
