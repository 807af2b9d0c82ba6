"""MuJoCo digital twin: an independent physical replay of an FTL execution.

The quasi-static mechanics model (:mod:`planner.mechanics`) is our own; this
module checks it against a physics engine nobody here wrote.  It builds an MJCF
model of the robot in the problem's channel, replays the FTL cycles (paper
Fig. 1 A2, steps 1-8) of a plan, and measures the wall
forces on the checkpoint rings the way the paper's rig does (Sec. V-B: single-
axis sensors on three 20 mm rings, per-segment mean force while passing,
highest per phase).

MuJoCo is an optional dependency (``pip install jammingsnake-planner[twin]``,
``mujoco>=4.0.1,<4.1``); it is imported lazily, and every entry point raises a
:class:`~planner.errors.BadInputError` naming the extra when it is missing.

The model (all SI: m, rad, N, s; see ``docs/twin.md`` for the rationale)
-------------------------------------------------------------------------
* **Body.**  Each of the ``N`` segments is a capsule of the body radius from its
  proximal to its distal pole (the same capsule chain the clearance checks use,
  :func:`planner.geometry.chain_clearance`).  Neighbours are joined by an exact
  *rolling-cap* joint (docs/conventions.md): two hinges about +z, one at the
  proximal segment's cap centre (``r`` behind its distal pole) and one at the
  distal segment's cap centre, coupled 1:1 by a joint equality, so the distal
  segment turns by ``theta`` while the line of centres turns by ``theta/2`` --
  exactly the rolling of two spheres of radius ``r``.  A base carrier behind the
  most proximal segment slides along the entry direction (position actuator).
  Joint ``j`` is the joint at the proximal end of body segment ``j`` (``j = 0``
  is the head's joint, ``j = N-1`` joins the base carrier).
* **Walls.**  2D tubes become short boxes along both walls (inner faces on the wall
  line, chords of <= ``wall_spacing``, 5 mm thick so that nothing tunnels).  A ring is a
  narrowing of its tube's own wall chords: the ring's inner radius over its thickness,
  opening at ``TwinSettings.ring_funnel_angle`` (20 deg) back to the pathway wall on
  both sides (the paper rig: walls widened by the fitted ``paper_rig_clearance``); the
  chords of the narrowing are the ring's geoms, so every touch of a ring is a contact
  with a ring geom.  Behind the entry the not-yet-deployed joints are locked (stiffly:
  the quasi-static model's rigid stub) and their segments ride in a frictionless
  straight guide.
* **FJM jamming.**  Every FJM ``i`` is tracked as an object of its own: its
  insertion (tip position along the body), whether it is jammed, and, while
  jammed, the joint angles it captured at the moment of jamming, stored along
  its own length.  A joint sitting at FJM coordinate ``v`` (slots behind the
  FJM's tip) gets a spring of the jammed stiffness whose rest angle is the
  captured rail interpolated at ``v`` -- so a jammed FJM that stays put in the
  world while the body slides over it (paper step 2) acts as a rail, and a joint
  jammed under-bent keeps the error.  Released FJMs and the body add springs
  of their (low) stiffness towards straight.  A rail whose tip lies inside a
  segment holds its joint only beyond the channel-play dead band (M3,
  ``TwinSettings.rail_tip_play``).  Stiffness and friction are the
  quasi-static model's calibrated parameters (:func:`params_from_mechanics`).
* **Tendons.**  The quasi-static model's law: one length-controlled tendon through
  every deployed joint, ``T = k_tendon * sp(sum_i c (l(q_i) - l(0)) + pull)``, the
  motor drawing in the eq. (1) length change that takes the head to its commanded
  bend.  MuJoCo solves it as a one-sided tendon-limit constraint (``x <= 0``), linearised
  every step with the exact eq. (1) moment arms ``r sin(alpha - q/2)`` as coefficients
  on both hinges of each rolling joint, its softness set so that its static stiffness is
  ``k_tendon`` (:meth:`TwinSim._tendon_update`); loose after the jam in FJM mode
  (Sec. III-C); in tendon-only mode the motor keeps the tendon length while the base
  advances, so the held tendon keeps bending the body (docs/mechanics.md).
* **Walls and friction.**  Coulomb contact friction ``mu_wall`` while the base
  advances (the quasi-static model's wall friction acts only then); the FJM channel
  friction as the model's M3 string (the axial force builds up proximally; a pushed
  FJM is compressed, the jammed rails are in tension while the body advances) while
  an FJM slides through the body (``TwinSettings.fjm_string``).
* **Quasi-statics.**  Light segments, damped joints (critical, plus ``k dt``: each
  explicit spring step becomes backward Euler) and slow, smooth motions; ring
  forces are low-pass filtered (centred moving average) before aggregation with
  :func:`planner.metrics.force_table`; MuJoCo's warning counters (``data.warning``)
  fail the run.  ``docs/twin.md`` lists every choice and where the twin and the
  quasi-static model disagree.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import BadInputError, ExecutionError, JSnakeError
from .fileio import json_safe

#: Install hint used in every "mujoco missing" error.
INSTALL_HINT = "pip install jammingsnake-planner[twin]"

#: MuJoCo warnings that fail a replay (indices into mjtWarning).
_FATAL_WARNINGS = ("mjWARN_CONTACTFULL", "mjWARN_CNSTRFULL", "mjWARN_BADQPOS",
                   "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")


class TwinInstabilityError(JSnakeError):
    """The MuJoCo replay went numerically wrong (a warning fired, a NaN, ...)."""


def _mujoco():
    """Import mujoco lazily; BadInputError with the install hint if it is missing."""
    try:
        import mujoco  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise BadInputError(
            "the MuJoCo twin needs the optional 'twin' extra (mujoco>=4.0.1,<4.1), which is "
            f"not installed: run `{INSTALL_HINT}` (or use --engine quasistatic).") from exc
    return mujoco


def available() -> bool:
    """True if mujoco can be imported (the twin extra is installed)."""
    try:
        _mujoco()
    except BadInputError:
        return False
    return True


# ---------------------------------------------------------------------------
# Parameters and settings
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class TwinParams:
    """Physical parameters of the twin (SI).

    mech : the quasi-static model's :class:`planner.mechanics.MechanicsParams`
        (stiffness of the body and of jammed/released FJMs, FJM channel friction,
        steering error and tendon coupling, the no-touch threshold and the real
        durations of every step, used as time weights of the per-segment means).
    wall_friction : Coulomb friction body/wall (default: the model's ``mu_wall``).  The
        twin applies it as true contact friction while the base advances (every step
        with ``TwinSettings.wall_friction_always``); the quasi-static model as lagged
        dead loads while the body advances.
    """

    mech: object
    wall_friction: float = 0.0

    def __getattr__(self, name):      # forward k_body, k_jammed, ... to mech
        if name == "mech":
            raise AttributeError(name)
        return getattr(self.mech, name)

    @property
    def source(self) -> str:
        return f"mechanics params version {getattr(self.mech, 'version', '?')}"


def params_from_mechanics(mech=None, wall_friction: float | None = None) -> TwinParams:
    """:class:`TwinParams` sharing the quasi-static model's calibrated parameters
    (``planner.mechanics.load_params()`` if ``mech`` is None); the wall friction is
    the model's ``mu_wall`` unless given."""
    if mech is None:
        from .mechanics import load_params  # noqa: PLC0415
        mech = load_params()
    if wall_friction is None:
        wall_friction = float(getattr(mech, "mu_wall", 0.0))
    return TwinParams(mech=mech, wall_friction=float(wall_friction))


@dataclass(frozen=True)
class TwinSettings:
    """Numerical settings of a replay (SI).  Defaults are coarse but stable.

    timestep : integrator step, s.
    advance_time, extend_time : simulated time to advance the base / extend an FJM by
        one segment, s.
    steer_time, switch_time, settle_time : simulated durations of a tendon steer,
        of a jam/release switch and of the settling dwell after each step, s.  (The
        real durations only weight the per-segment means, as in the quasi-static model.)
    filter_window : centred moving-average window of the ring forces, s.
    sample_every : record every k-th step.
    wall_spacing : maximum chord length of the wall boxes, m.
    wall_thickness : thickness of the wall boxes, m (5 mm; 2 mm let a body kicked
        into a wall go through it).
    armature : added rotational inertia of every hinge, kg m^2.
    segment_mass : kg (mass scaling: quasi-static results do not depend on it).
    damping_ratio : joint damping as a fraction of critical (per current stiffness).
    contact_timeconst, contact_dampratio, contact_solimp : MuJoCo solref / solimp of every
        contact (MuJoCo impedance: dmin dmax width).
    base_kp : base slide position gain, N/m; base_force : its force limit, N (a stalled
        base is reported, not hidden).
    tendon_max : N, a tension at or above this is reported (``tendon_saturated``); the
        tendon itself is a constraint of stiffness ``k_tendon`` and is not capped.
    jam_ramp_time : s, a jamming FJM stiffens from k_released to k_jammed over this
        simulated time (an instant switch under the held tendon rang: 65 N).
    steer_servo, servo_gain : FJM mode: after the eq. (1) pull the tendon motor servos
        the pull until the head joints' mean reaches the command (tension capped at
        the model's ``tendon_max_tension``), as the quasi-static model's M3 drive;
        the steer then takes 2 x ``steer_time`` (35 % ramp, 65 % servo, corrections
        every 25 ms); gain per correction, scaled by the head's eq. (1) arm.
    wall_friction_always : wall/ring Coulomb friction in every step (default: only while
        the base advances, as in the quasi-static model).
    implicit_springs : add ``k * timestep`` to the damping of every joint spring and
        of the base servo (MuJoCo integrates damping implicitly, springs explicitly:
        with it each spring's step is backward Euler, stable at any stiffness; no
        force at rest).  False only to test the instability checks.
    guide_clearance : radial clearance of the straight guide behind the entry, m.
    lock_stiffness : N m/rad added to the joints still behind the entry (the rigid stub).
        20: with the former 0.3 the joint at the entry bent 1.6 deg under the deployed
        body's load, and its deployment jumped the held tendon's stretch by 0.18 mm.
    nose_corner : corner radius of the head's front, as a fraction of the body radius
        (0.05-0.99).  0.6 (4.5 mm): the quasi-static model's rings only push a body
        sample sideways (no axial face), and with the fitted rig clearance
        (`paper_rig_clearance`, 8.5 mm when this was set) the rings protrude that far from
        the pathway walls; the former 0.2 (1.5 mm) let the
        head's flat front catch the middle ring's lip on C-Gentle (docs/twin.md).
    ring_funnel_angle : rad, half-angle at which a ring narrower than its pathway (the
        paper rig: walls widened by the fitted ``paper_rig_clearance``) opens from its
        inner radius back to the pathway wall, on both sides (20 deg).  The quasi-static
        ring is a lateral-only sample at the ring's axial position, with no end face; a
        lip with an end face (the former 3 mm flat lip, or a 10 mm round lip whose
        45 deg flank the head met head-on) blocked the under-bent head on the sharp
        channels and the body buckled behind it (docs/twin.md).
    ring_exit_angle : rad, the same on the ring's far side (20 deg, symmetric).  A steep
        far side (70 deg, tried so that a tilted segment touches only the ring's edge, as
        the quasi-static ring's one sample) made the bottom-ring cells worse on S-Sharp
        (tendon-only 207 / 198 / 224 mN in phases 1-3 against qs NT / 16 / 9.5): the body
        caught its edge.
    rail_tip_play : mirror the model's M3 rail-tip dead band (a jammed FJM whose tip
        lies inside a joint's distal segment, overlap ``w L``, holds that joint only
        beyond ``(c/2)/(w L) - (c/2)/L``, c = ``fjm_channel_play``; applied torque,
        docs/mechanics.md "rail tip play").  False: M2's plain spring.
    fjm_string : the FJM channel friction as the model's M3 string (axial force
        ``S_j`` builds up proximally; ``S_dist u_j - S_prox u_{j+1}`` at each joint,
        jammed rails in tension while the body advances, a pushed FJM compressed).
        False: M2's friction along the body plus the extension's capstan push.
    """

    timestep: float = 1.0e-3
    advance_time: float = 0.8
    extend_time: float = 0.4
    steer_time: float = 0.5
    switch_time: float = 0.03
    settle_time: float = 0.16
    filter_window: float = 0.03
    sample_every: int = 4
    wall_spacing: float = 0.002
    wall_thickness: float = 0.005
    armature: float = 1.0e-6
    segment_mass: float = 0.0005
    damping_ratio: float = 1.0
    contact_timeconst: float = 0.004
    contact_dampratio: float = 1.0
    contact_solimp: str = "0.95 0.99 0.0005"
    base_kp: float = 2.0e4
    base_force: float = 20.0
    tendon_max: float = 50.0
    jam_ramp_time: float = 0.1
    steer_servo: bool = True
    servo_gain: float = 0.5
    wall_friction_always: bool = False
    implicit_springs: bool = True
    guide_clearance: float = 5.0e-5
    lock_stiffness: float = 20.0
    nose_corner: float = 0.6
    ring_funnel_angle: float = math.radians(20.0)
    ring_exit_angle: float = math.radians(20.0)
    rail_tip_play: bool = True
    fjm_string: bool = True

    def halved(self) -> TwinSettings:
        """The same replay with half the time step (for convergence checks)."""
        return replace(self, timestep=0.5 * self.timestep, sample_every=2 * self.sample_every)


# ---------------------------------------------------------------------------
# Geometry -> MJCF
# ---------------------------------------------------------------------------
@dataclass
class TwinLayout:
    """What :func:`build_mjcf` put where (names and indices the replay needs).

    xml : the MJCF text.
    n_segments : N.
    ring_names : checkpoint names in problem order.
    wall_count : number of plain wall boxes; ring_geoms[i] : names of ring i's geoms.
    entry, direction, normal : (3,) m / unit, the entry frame in the plane.
    """

    xml: str
    n_segments: int
    ring_names: list
    ring_geoms: list
    wall_count: int
    entry: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    meta: dict = field(default_factory=dict)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _box_xml(name, a, b, side_normal, thickness, half_height, cls):
    """A box whose inner face is the chord a-b (in the plane), extruded along -side_normal."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    t = b - a
    length = float(np.linalg.norm(t))
    t = t / length
    n_out = -np.asarray(side_normal, float)         # away from the free space
    # make the in-plane normal exactly perpendicular to the chord
    n_out = n_out - t * float(n_out @ t)
    n_out /= np.linalg.norm(n_out)
    centre = 0.5 * (a + b) + 0.5 * thickness * n_out
    zaxis = np.cross(t, n_out)
    yaxis = np.cross(zaxis, t)
    return (f'<geom name="{name}" class="{cls}" type="box" pos="{_fmt(centre)}" '
            f'xyaxes="{_fmt(t)} {_fmt(yaxis)}" '
            f'size="{0.5 * length + 0.25 * thickness:.9g} {0.5 * thickness:.9g} '
            f'{half_height:.9g}"/>')


def _inside_other_channel(problem, ci, pts):
    """(M,) bool: points inside the free space of any channel other than ``ci``."""
    inside = np.zeros(len(pts), dtype=bool)
    for cj, ch in enumerate(problem.channels):
        if cj == ci:
            continue
        d = np.linalg.norm(pts[:, None, :] - np.asarray(ch.points)[None, :, :], axis=-1)
        k = np.argmin(d, axis=1)
        inside |= d[np.arange(len(pts)), k] < np.asarray(ch.radius)[k] - 1e-6
    return inside


def _resample(ch, s_new):
    """Centreline points, tangents and radius of channel ``ch`` at arc lengths ``s_new``."""
    s = np.asarray(ch.s, float)
    P = np.asarray(ch.points, float)
    T = np.asarray(ch.tangents, float)
    pts = np.stack([np.interp(s_new, s, P[:, k]) for k in range(3)], axis=-1)
    tan = np.stack([np.interp(s_new, s, T[:, k]) for k in range(3)], axis=-1)
    tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
    rad = np.interp(s_new, s, np.asarray(ch.radius, float))
    return pts, tan, rad


def _tube_radius_at(problem, p):
    """Inner radius (m) of the tube whose centreline passes nearest ``p`` (None if none)."""
    best = None
    for ch in problem.channels:
        d = np.linalg.norm(np.asarray(ch.points, float) - p, axis=1)
        k = int(np.argmin(d))
        if best is None or d[k] < best[0]:
            best = (d[k], float(np.asarray(ch.radius)[k]))
    return None if best is None or best[0] > 1e-3 else best[1]


def build_mjcf(problem, *, params: TwinParams | None = None,
               settings: TwinSettings | None = None, segment_count: int | None = None
               ) -> TwinLayout:
    """MJCF of the robot in the problem's channels (planar problems).

    Parameters
    ----------
    problem : :class:`planner.problem.Problem` with ``dim == 2`` (channels in the
        x-y plane, entry pose, checkpoints).
    params : :class:`TwinParams` (wall friction); settings : :class:`TwinSettings`.
    segment_count : number of body segments N (default ``problem.robot.segment_count``).

    Returns a :class:`TwinLayout` (MJCF text + names).  Raises BadInputError for
    3D problems (not supported by this version of the twin).
    """
    params = params or params_from_mechanics()
    st = settings or TwinSettings()
    if getattr(problem, "dim", 2) != 2:
        raise BadInputError(
            f"{problem.file or problem.name}: the MuJoCo twin supports planar problems "
            "(dim = 2) only in this version; use --engine quasistatic for 3D problems.")
    spec = problem.robot
    N = int(segment_count or spec.segment_count)
    L = spec.segment_length
    R = spec.radius
    r = spec.cap_radius
    e = np.asarray(problem.entry.position, float)
    d = np.asarray(problem.entry.direction, float)
    d = d / np.linalg.norm(d)
    nrm = np.cross([0.0, 0.0, 1.0], d)          # left normal in the plane
    hz = 2.0 * R                                 # wall half height (out of plane)
    th = st.wall_thickness

    geoms = []
    ring_geoms = [[] for _ in problem.checkpoints]
    # the paper's rig: the pathway is wider than its 20 mm rings (the quasi-static model's
    # fitted paper_rig_clearance, problems with a [paper] table only)
    extra = float(getattr(params.mech, "paper_rig_clearance", 0.0) or 0.0) \
        if getattr(problem, "paper", None) else 0.0
    # rings: a ring on a tube is a narrowing of that tube's own wall chords (the ring's
    # inner radius over its thickness, opening at ``ring_funnel_angle`` back to the
    # pathway wall on both sides: the quasi-static ring is a lateral-only sample without
    # an end face); a ring off every tube is a thin lip per side
    taper = math.tan(min(max(float(st.ring_funnel_angle), math.radians(1.0)),
                         math.radians(89.0)))
    taper_out = math.tan(min(max(float(st.ring_exit_angle), math.radians(1.0)),
                             math.radians(89.0)))
    on_channel = {ci: [] for ci in range(len(problem.channels))}  # ci -> (ri, s, R, h)
    for ri, cp in enumerate(problem.checkpoints):
        c = np.asarray(cp.position, float)
        h = 0.5 * float(cp.thickness)
        best = None
        for ci, ch in enumerate(problem.channels):
            P = np.asarray(ch.points, float)
            dd = np.linalg.norm(P - c, axis=1)
            k = int(np.argmin(dd))
            if dd[k] < 1e-3 and (best is None or dd[k] < best[0]):
                # arc length of the ring centre on this channel (projected on its tangent)
                s_c = float(np.asarray(ch.s, float)[k]
                            + (c - P[k]) @ np.asarray(ch.tangents, float)[k])
                best = (dd[k], ci, s_c)
        if best is not None:
            on_channel[best[1]].append((ri, best[2], float(cp.inner_radius), h))
            continue
        ax = np.asarray(cp.axis, float)
        ax = ax / np.linalg.norm(ax)
        n_r = np.cross([0.0, 0.0, 1.0], ax)
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            name = f"ring{ri}{side}"
            ring_geoms[ri].append(name)
            off = c + sgn * (cp.inner_radius + h) * n_r
            a, b = off - 0.5 * h * ax, off + 0.5 * h * ax
            geoms.append(f'<geom name="{name}" class="ring" type="capsule" '
                         f'fromto="{_fmt(a)} {_fmt(b)}" size="{h:.9g}"/>')

    # channel walls (and the rings on them)
    n_wall = 0
    for ci, ch in enumerate(problem.channels):
        s = np.asarray(ch.s, float)
        npts = max(2, int(math.ceil((s[-1] - s[0]) / st.wall_spacing)) + 1)
        grid = list(np.linspace(s[0], s[-1], npts))
        rings_here = on_channel[ci]
        for _ri, s_r, R_r, h in rings_here:   # wall breaks exactly at ring faces
            step = max(0.0, float(np.interp(s_r, s, np.asarray(ch.radius, float)))
                       + extra - R_r)
            for x in (s_r - h - step / taper, s_r - h, s_r + h, s_r + h + step / taper_out):
                if s[0] < x < s[-1]:
                    grid.append(x)
        grid = np.unique(np.asarray(grid))
        pts, tan, rad = _resample(ch, grid)
        rad = rad + extra
        owner = np.full(len(grid), -1)        # ring owning the wall at each grid point
        for ri, s_r, R_r, h in rings_here:
            prof = R_r + np.where(grid < s_r, taper, taper_out) \
                * np.maximum(np.abs(grid - s_r) - h, 0.0)
            take = (prof < rad + 1e-9) | (np.abs(grid - s_r) <= h + 1e-9)
            rad = np.where(take, np.minimum(rad, prof), rad)
            owner = np.where(take, ri, owner)
        nl = np.cross(np.array([0.0, 0.0, 1.0])[None, :], tan)
        for sgn, side in ((1.0, "l"), (-1.0, "r")):
            w = pts + sgn * rad[:, None] * nl
            mids = 0.5 * (w[1:] + w[:-1])
            behind = ((mids - e) @ d < -1e-9) & (np.abs((mids - e) @ nrm) < R + 4 * th)
            other = _inside_other_channel(problem, ci, mids)
            for k in range(len(w) - 1):
                if behind[k] or other[k]:
                    continue
                side_n = sgn * nl[k]
                ri = int(owner[k]) if owner[k] == owner[k + 1] else -1
                if ri >= 0:
                    name = f"ring{ri}{side}{k}"
                    ring_geoms[ri].append(name)
                    geoms.append(_box_xml(name, w[k], w[k + 1], -side_n, th, hz, "ring"))
                    continue
                geoms.append(_box_xml(f"w{ci}{side}{k}", w[k], w[k + 1], -side_n, th, hz,
                                      "wall"))
                n_wall += 1
    # straight guide behind the entry (frictionless), long enough for the whole body
    g_len = (N + 1) * L + 2 * R
    for sgn, side in ((1.0, "l"), (-1.0, "r")):
        off = sgn * (R + st.guide_clearance) * nrm
        geoms.append(_box_xml(f"guide{side}", e + off - g_len * d, e + off, -sgn * nrm, th,
                              hz, "guide"))

    # ---- the robot chain ---------------------------------------------------
    heading = math.atan2(d[1], d[0])
    base_pos = e - N * L * d
    seg_I = st.segment_mass * (3 * R * R + L * L) / 12.0
    seg_Ia = 0.5 * st.segment_mass * R * R
    parts = []
    close = []
    parts.append(f'<body name="base" pos="{_fmt(base_pos)}" euler="0 0 {heading:.12g}">'
                 f'<inertial pos="{-0.5 * L:.9g} 0 0" mass="{10 * st.segment_mass:.9g}" '
                 f'diaginertia="{seg_Ia:.9g} {seg_I:.9g} {seg_I:.9g}"/>'
                 '<joint name="slide" type="slide" axis="1 0 0" damping="0"/>'
                 '<site name="tipref" pos="0 0 0"/>')
    close.append("</body>")
    alpha = spec.tendon_polar
    ox_d = L - r + r * math.cos(alpha)          # distal tendon outlet, axial (segment frame)
    ox_p = r - r * math.cos(alpha)              # proximal outlet
    oy = r * math.sin(alpha)                    # lateral (= rho_t)
    parts[-1] += (f'<site name="dl{N}" pos="{-r + r * math.cos(alpha):.9g} {oy:.9g} 0"/>'
                  f'<site name="dr{N}" pos="{-r + r * math.cos(alpha):.9g} {-oy:.9g} 0"/>')
    for j in range(N - 1, -1, -1):
        # roll body at the proximal cap centre (r behind the parent's distal pole)
        ppos = f"{-r:.9g} 0 0" if j == N - 1 else f"{L - r:.9g} 0 0"
        if j == 0:    # the head: no nose beyond its distal pole, a front with round corners
            rn = min(max(float(st.nose_corner), 0.05), 0.99) * R   # corner radius
            xf = L - rn
            yf = R - rn
            body_geom = (f'<geom name="g{j}" class="seg" type="capsule" '
                         f'fromto="0 0 0 {L - R:.9g} 0 0" size="{R:.9g}"/>'
                         f'<geom name="g{j}n" class="seg" type="capsule" '
                         f'fromto="{xf:.9g} {-yf:.9g} 0 {xf:.9g} {yf:.9g} 0" size="{rn:.9g}"/>'
                         f'<geom name="g{j}sl" class="seg" type="capsule" '
                         f'fromto="{L - R:.9g} {yf:.9g} 0 {xf:.9g} {yf:.9g} 0" size="{rn:.9g}"/>'
                         f'<geom name="g{j}sr" class="seg" type="capsule" '
                         f'fromto="{L - R:.9g} {-yf:.9g} 0 {xf:.9g} {-yf:.9g} 0" '
                         f'size="{rn:.9g}"/>')
        else:
            body_geom = (f'<geom name="g{j}" class="seg" type="capsule" '
                         f'fromto="0 0 0 {L:.9g} 0 0" size="{R:.9g}"/>')
        parts.append(f'<body name="roll{j}" pos="{ppos}">'
                     '<inertial pos="0 0 0" mass="1e-5" diaginertia="1e-11 1e-11 1e-11"/>'
                     f'<joint name="a{j}" class="hinge"/>'
                     f'<body name="seg{j}" pos="{r:.9g} 0 0">'
                     f'<inertial pos="{0.5 * L:.9g} 0 0" mass="{st.segment_mass:.9g}" '
                     f'diaginertia="{seg_Ia:.9g} {seg_I:.9g} {seg_I:.9g}"/>'
                     f'<joint name="b{j}" class="hinge" pos="{r:.9g} 0 0"/>'
                     + body_geom +
                     f'<site name="tip{j}" pos="{L:.9g} 0 0"/>'
                     f'<site name="pl{j}" pos="{ox_p:.9g} {oy:.9g} 0"/>'
                     f'<site name="pr{j}" pos="{ox_p:.9g} {-oy:.9g} 0"/>'
                     f'<site name="dl{j}" pos="{ox_d:.9g} {oy:.9g} 0"/>'
                     f'<site name="dr{j}" pos="{ox_d:.9g} {-oy:.9g} 0"/>')
        close.append("</body></body>")
    chain = "".join(parts) + "".join(reversed(close))

    eqs = "".join(f'<joint joint1="b{j}" joint2="a{j}" polycoef="0 1 0 0 0" '
                  'solref="0.002 1"/>' for j in range(N))
    # critical damping plus kp dt (backward Euler of the stiff position servo)
    base_kv = 2 * math.sqrt(st.base_kp * 10 * st.segment_mass) \
        + (st.base_kp * st.timestep if st.implicit_springs else 0.0)
    acts = (f'<actuator><position name="base_act" joint="slide" kp="{st.base_kp:.9g}" '
            f'forcerange="{-st.base_force:.9g} {st.base_force:.9g}" '
            f'kv="{base_kv:.9g}"/></actuator>')
    # the held tendon: a one-sided limit constraint whose coefficients (the eq. (1)
    # moment arms), limit and softness are set during the replay (TwinSim._tendon_update)
    tendon = ('<tendon><fixed name="tdn" damping="0" limited="true" range="-1000 1000" '
              'solreflimit="-1000 -63" solimplimit="0.999 0.999 0.001">'
              + "".join(f'<joint joint="a{j}" coef="0"/><joint joint="b{j}" coef="0"/>'
                        for j in range(N)) + "</fixed></tendon>")
    g = problem.gravity
    grav = np.zeros(3) if g is None else np.asarray(g, float)
    mu = params.wall_friction
    solref = f"{st.contact_timeconst:.9g} {st.contact_dampratio:.9g}"
    xml = f"""<mujoco model="jammingsnake-twin">
<compiler angle="radian" autolimits="true"/>
<option timestep="{st.timestep:.9g}" gravity="{_fmt(grav)}" integrator="implicitfast"
        cone="elliptic" solver="Newton" iterations="100" tolerance="1e-10">
  <flag autoreset="disable"/>
</option>
<size memory="32M"/>
<default>
  <joint armature="{st.armature:.9g}"/>
  <default class="hinge"><joint type="hinge" axis="0 0 1" damping="0" limited="true"
      range="{-0.5 * spec.bend_limit_max:.9g} {0.5 * spec.bend_limit_max:.9g}"
      solreflimit="0.002 1" solimplimit="0.99 0.999 0.001"/></default>
  <default class="seg"><geom contype="3" conaffinity="0" condim="3" friction="{mu:.9g} 0 0"
      solref="{solref}" solimp="{st.contact_solimp}" margin="0"/></default>
  <default class="wall"><geom contype="0" conaffinity="1" condim="3" friction="{mu:.9g} 0 0"
      solref="{solref}" solimp="{st.contact_solimp}" rgba=".6 .6 .7 1"/></default>
  <default class="ring"><geom contype="0" conaffinity="1" condim="3" friction="{mu:.9g} 0 0"
      solref="{solref}" solimp="{st.contact_solimp}" rgba=".9 .3 .2 1"/></default>
  <default class="guide"><geom contype="0" conaffinity="2" condim="1" friction="0 0 0"
      solref="{solref}" solimp="{st.contact_solimp}" rgba=".3 .3 .3 .3"/></default>
</default>
<worldbody>
{chr(10).join(geoms)}
{chain}
</worldbody>
<equality>{eqs}</equality>
{tendon}
{acts}
</mujoco>
"""
    return TwinLayout(xml=xml, n_segments=N, ring_names=[cp.name for cp in problem.checkpoints],
                      ring_geoms=ring_geoms, wall_count=n_wall, entry=e, direction=d,
                      normal=nrm, meta={"cap_radius": r, "segment_length": L, "radius": R,
                                        "rho_t": spec.tendon_radial})


# ---------------------------------------------------------------------------
# The simulation: model + FJM bookkeeping + recording
# ---------------------------------------------------------------------------
_GENTLE = math.radians(10.0)


def _passage(bend, twist, psi, radius):
    """Eq. (1) passage length (m), numpy (same formula as planner.kinematics)."""
    phi = np.arctan(np.tan(psi) * np.cos(twist))
    return 2 * radius * (1 - np.cos(psi) / np.cos(phi) * np.cos(phi - bend / 2))


def fjm_friction_force(spec, mech, bend, azimuth_rel=None):
    """Sliding friction (N) of one FJM through one joint passage of bend ``bend`` (rad,
    >= 0, array): the quasi-static model's law, the same for every FJM
    (:func:`planner.mechanics.ftl.fjm_friction_mean`, docs/mechanics.md "Friction of the
    FJMs"): ``f_base + f_theta * bend + f_off * mean_c(l_c(theta') - l_c(10 deg))`` with
    ``theta' = 10 deg + sp(bend - 10 deg)`` and ``l_c`` the eq. (1) passage of channel c.
    ``azimuth_rel`` is ignored (kept for callers of the side-dependent version)."""
    del azimuth_rel
    from .mechanics.ftl import fjm_friction_mean  # noqa: PLC0415
    return np.asarray(fjm_friction_mean(spec, mech, np.asarray(bend, float)), float)


@dataclass
class _Fjm:
    """Bookkeeping of one FJM.  ``ext`` = tip position relative to the head tip, in
    slots (0 = at the head tip, < 0 behind it); ``rail_v``/``rail_q`` = captured joint
    angles (rad) against their FJM coordinate v (slots behind the FJM tip)."""

    azimuth: float
    ext: float = 0.0
    jammed: bool = False
    inserted: bool = True
    set: float = 1.0
    rail_v: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rail_q: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class TwinRecord:
    """One recorded sample, in the shape :func:`planner.metrics.force_table` reads.

    time s; kind (step label); phase (1..); duration s (the real time this sample
    stands for: the step's real duration split over its samples); ring_force
    (n_rings, N) N (filtered after the run); passing (n_rings, N) bool; prox, dist
    (N, 3) m segment poles; q (N,) rad joint bends; inserted (slots deployed);
    wall_force N (all wall contacts); tension N.
    """

    time: float
    kind: str
    phase: int
    duration: float
    ring_force: np.ndarray
    passing: np.ndarray
    prox: np.ndarray
    dist: np.ndarray
    q: np.ndarray
    inserted: float
    wall_force: float
    tension: float
    jammed: tuple = ()
    ext: tuple = ()


class TwinSim:
    """A compiled twin (MuJoCo model + data) with the FJM/tendon state machine.

    Built by :func:`make_sim`; the replay drives it through :meth:`release`,
    :meth:`jam`, :meth:`advance`, :meth:`extend`, :meth:`steer`, :meth:`slack`,
    :meth:`settle`; each steps the physics and records :class:`TwinRecord` samples.
    """

    def __init__(self, problem, params: TwinParams, settings: TwinSettings,
                 segment_count: int | None = None):
        mj = _mujoco()
        self.mj = mj
        self.problem = problem
        self.params = params
        self.mech = params.mech
        self.spec = problem.robot
        self.st = settings
        self.layout = build_mjcf(problem, params=params, settings=settings,
                                 segment_count=segment_count)
        try:
            self.m = mj.MjModel.from_xml_string(self.layout.xml)
        except ValueError as exc:  # pragma: no cover - a bug in build_mjcf
            raise TwinInstabilityError(f"MuJoCo rejected the generated model: {exc}") from exc
        self.d = mj.MjData(self.m)
        m = self.m
        N = self.N = self.layout.n_segments
        self.L = self.spec.segment_length
        obj = mj.mjtObj

        def nid(kind, name):
            return mj.mj_name2id(m, kind, name)

        self.ja = np.array([nid(obj.mjOBJ_JOINT, f"a{j}") for j in range(N)])
        self.jb = np.array([nid(obj.mjOBJ_JOINT, f"b{j}") for j in range(N)])
        self.qa, self.qb = m.jnt_qposadr[self.ja], m.jnt_qposadr[self.jb]
        self.va, self.vb = m.jnt_dofadr[self.ja], m.jnt_dofadr[self.jb]
        self.slide_q = m.jnt_qposadr[nid(obj.mjOBJ_JOINT, "slide")]
        self.base_act = nid(obj.mjOBJ_ACTUATOR, "base_act")
        self.tdn = nid(obj.mjOBJ_TENDON, "tdn")
        self.tdn_wrap = int(m.tendon_adr[self.tdn]) + np.arange(2 * N)   # a0 b0 a1 b1 ...
        self._lim_tendon = int(mj.mjtConstraint.mjCNSTR_LIMIT_TENDON)
        self._tendon_d = 0.999       # impedance of the tendon constraint (solimplimit)
        self._fric = np.zeros(m.nv)
        self.fric_scale = 1.0
        self.geom_seg = np.full(m.ngeom, -1, dtype=int)
        self.geom_ring = np.full(m.ngeom, -1, dtype=int)
        self.geom_guide = np.zeros(m.ngeom, dtype=bool)
        for j in range(N):
            self.geom_seg[nid(obj.mjOBJ_GEOM, f"g{j}")] = j
        for nm in ("g0n", "g0sl", "g0sr"):
            self.geom_seg[nid(obj.mjOBJ_GEOM, nm)] = 0
        self.seg_geoms = [np.nonzero(self.geom_seg == j)[0] for j in range(N)]
        for ri, names in enumerate(self.layout.ring_geoms):
            for nm in names:
                self.geom_ring[nid(obj.mjOBJ_GEOM, nm)] = ri
        for nm in ("guidel", "guider"):
            self.geom_guide[nid(obj.mjOBJ_GEOM, nm)] = True
        self._fric_geoms = np.nonzero(~self.geom_guide)[0]
        self._wall_friction(settings.wall_friction_always)
        self.site_tip = np.array([nid(obj.mjOBJ_SITE, f"tip{j}") for j in range(N)])
        self.body_seg = np.array([nid(obj.mjOBJ_BODY, f"seg{j}") for j in range(N)])
        self.body_roll = np.array([nid(obj.mjOBJ_BODY, f"roll{j}") for j in range(N)])
        self.body_base = nid(obj.mjOBJ_BODY, "base")
        self.Kt = self.Qt = self.Dt = np.zeros(N)
        self.fjms = [_Fjm(azimuth=float(az)) for az in self.spec.fjm_azimuths]
        self.n_rings = len(self.layout.ring_names)
        rr = self.spec.cap_radius + 0.5 * self.L
        self.hinge_inertia = settings.armature + settings.segment_mass * rr * rr
        self.K = np.full(N, self.mech.k_body)
        self.steer_on = False
        self.steer_k = 1
        self.records: list[TwinRecord] = []
        self.max_penetration = 0.0     # deepest loaded contact seen, m
        self.max_tension = 0.0
        self.stalls: list = []         # (cycle, shortfall m) of advances the base missed
        self.kind = "start"
        self.cycle = -1
        self._weight = 0.0
        self._buf = np.zeros(6)
        self._steps = 0
        self._last_time = 0.0
        self.base_target = 0.0
        self.inserted = 0          # slots deployed (integer after each advance)
        # tendon state: tension T >= 0 on side sigma; steering of the k head joints
        self.T = 0.0
        self.sigma = 1.0
        self.tendon_pull = 0.0
        self.mode = "fjm"
        self.steer_on = False
        self.steer_k = 1
        self.sliders: list = []    # (fjm index, direction) sliding through the body now
        self._route = _route_s(problem)
        self.update_springs()
        self._update_guide()
        mj.mj_forward(m, self.d)

    # ---- state ------------------------------------------------------------
    def joint_angles(self) -> np.ndarray:
        """(N,) signed joint bends q_j = a_j + b_j, rad (> 0 = left turn)."""
        q = self.d.qpos
        return q[self.qa] + q[self.qb]

    def base_slots(self) -> float:
        """Base advance in slots (actual slide position / L)."""
        return float(self.d.qpos[self.slide_q]) / self.L

    def deployed_mask(self) -> np.ndarray:
        """(N,) bool: joint j is past the entry (its path index >= 0)."""
        return ~self._behind()

    def _behind(self) -> np.ndarray:
        """(N,) bool: joint j is still behind the entry (commanded base position; a
        joint within 1 % of a slot of the entry counts as deployed, as in the
        quasi-static model's floor(ell))."""
        return (self.base_target / self.L - 1.0 - np.arange(self.N)) < -0.01

    def _update_guide(self) -> None:
        """Only segments whose proximal joint is still behind the entry touch the guide
        (a deployed segment's rounded end must not be held by it)."""
        behind = self._behind()
        for j in range(self.N):
            self.m.geom_contype[self.seg_geoms[j]] = 3 if behind[j] else 1

    def update_springs(self) -> None:
        """Set every hinge's stiffness, rest angle and damping from the FJM states
        (combined stiffness and stiffness-weighted rest of the body and every FJM
        spanning the joint, as in the quasi-static model)."""
        mech = self.mech
        N = self.N
        K = np.full(N, float(mech.k_body))
        Kq = np.zeros(N)
        # rail tips (M3): a jammed FJM whose tip lies inside joint j's distal segment
        # (overlap w L, 0 < w < 1) acts through a dead band (c/2)/(w L) - (c/2)/L
        Kt, KQt, KDt = np.zeros(N), np.zeros(N), np.zeros(N)
        half = 0.5 * float(getattr(mech, "fjm_channel_play", 0.0))
        jv = np.arange(N) + 1.0                      # slots from the head tip to joint j
        for f in self.fjms:
            if not f.inserted:
                continue
            v = jv + f.ext
            w = np.clip(v, 0.0, 1.0)
            if f.jammed and f.rail_v.size:
                rest = np.interp(v, f.rail_v, f.rail_q, left=0.0)
                a = float(f.set)                  # 0 -> 1 while the vacuum builds up
                tip = (w > 0.0) & (w < 1.0 - 1e-9) & (half > 0.0) & self.st.rail_tip_play
                kj = w * a * mech.k_jammed
                K += np.where(tip, 0.0, kj) + w * (1.0 - a) * mech.k_released
                Kq += np.where(tip, 0.0, kj * rest)
                kt = np.where(tip, kj, 0.0)
                Kt += kt
                KQt += kt * rest
                KDt += kt * np.where(tip, half / np.maximum(w * self.L, 1e-9)
                                     - half / self.L, 0.0)
            else:
                K += w * mech.k_released
        nz = Kt > 0.0
        self.Kt = Kt
        self.Qt = np.where(nz, KQt / np.where(nz, Kt, 1.0), 0.0)
        self.Dt = np.where(nz, KDt / np.where(nz, Kt, 1.0), 0.0)
        # joints behind the entry belong to the rigid, guided stub (as in the
        # quasi-static model): locked straight
        behind = self._behind()
        K = K + behind * self.st.lock_stiffness
        self.K = K
        ref = Kq / K
        m = self.m
        kh = 2.0 * K                                  # per hinge (theta = a + b)
        m.jnt_stiffness[self.ja] = kh
        m.jnt_stiffness[self.jb] = kh
        m.qpos_spring[self.qa] = 0.5 * ref
        m.qpos_spring[self.qb] = 0.5 * ref
        self.kh = kh
        self._update_damping()

    def _update_damping(self) -> None:
        """Joint damping at ``damping_ratio`` of critical for the current stiffness
        (quasi-static settling), plus ``k dt`` (backward Euler, see below)."""
        kd = self.kh + 2.0 * self.Kt      # the rail tips' springs (applied) count too
        dt = float(self.m.opt.timestep)
        # critical damping plus k dt: MuJoCo integrates damping implicitly but springs
        # explicitly; the extra k dt turns each spring's step into a backward-Euler one
        # (unconditionally stable; no force at rest, so the statics are unchanged)
        damp = 2.0 * self.st.damping_ratio * np.sqrt(kd * self.hinge_inertia) \
            + (kd * dt if self.st.implicit_springs else 0.0)
        self.m.dof_damping[self.va] = damp
        self.m.dof_damping[self.vb] = damp

    # ---- loads applied every step -----------------------------------------
    def _coupling(self) -> np.ndarray:
        """(N,) share of the tension acting on each joint: ``tendon_coupling`` (1: the
        tendon is anchored in the tip and runs through every deployed joint) on the
        deployed joints, 0 behind the entry."""
        return np.where(self.deployed_mask(), float(self.mech.tendon_coupling), 0.0)

    def _passage(self, q) -> np.ndarray:
        """In-plane passage length (m) of the active tendon at joint bends q (eq. 1)."""
        r, a = self.spec.cap_radius, self.spec.tendon_polar
        # past q = 2 alpha (15 deg) the outlets touch: the length stays at its minimum,
        # consistent with the zero moment arm there (the plain formula would grow again
        # and stretch the tendon through joints it can no longer pull: it rang to 66 N)
        return 2 * r * (1 - np.cos(np.maximum(a - self.sigma * np.asarray(q, float) / 2,
                                              0.0)))

    def _tendon_update(self) -> None:
        """Set the held tendon's constraint for the coming step (the quasi-static model's
        law, docs/mechanics.md "tendon drive": ``T = k_tendon sp(x)``, ``x = sum_i c_i
        (l(q_i) - l(0)) + pull``, eq. (1) lengths, while its motor holds it).

        MuJoCo sees it as a one-sided tendon-limit constraint ``x <= 0`` (slack: no
        force), linearised at the current bends: the fixed tendon's coefficients are the
        eq. (1) arms ``dx/dq_j = -sigma c_j r sin(alpha - sigma q_j / 2)`` (zero, never
        negative, past 15 deg, where the outlets touch) on both hinges of each joint,
        its upper limit ``sum_j (dx/dq_j) q_j - x``.  The constraint's softness is set so
        that its static stiffness is exactly ``k_tendon`` (MuJoCo: force / violation =
        k / ((1 - d) w) for solref = (-k, -b), impedance d and inverse weight w; w is set
        to the tendon's real inverse inertia ``J M^-1 J^T``).  A constraint is solved
        implicitly with the contacts; the former explicit tension (k_tendon r^2 / I ~
        (1500 rad/s)^2 per joint at a 1 ms step) rang between slack and the 50 N cap and
        blew up the sharp-channel replays (docs/twin.md)."""
        m = self.m
        if not self.steer_on:
            m.wrap_prm[self.tdn_wrap] = 0.0
            m.tendon_range[self.tdn] = (-1.0e3, 1.0e3)
            return
        q = self.joint_angles()
        g = -self.sigma * self._coupling() * np.maximum(
            self.spec.cap_radius * np.sin(self.spec.tendon_polar - 0.5 * self.sigma * q), 0.0)
        x = self._stretch()
        m.wrap_prm[self.tdn_wrap] = np.repeat(g, 2)
        m.tendon_range[self.tdn] = (-1.0e3, float(g @ q) - x)
        J = np.zeros(m.nv)
        J[self.va] = g
        J[self.vb] = g
        MJ = np.zeros(m.nv)
        self.mj.mj_solveM(m, self.d, MJ.reshape(1, -1), J.reshape(1, -1))
        w = max(float(J @ MJ), 1e-9)
        k = float(self.mech.k_tendon) * (1.0 - self._tendon_d) * w
        m.tendon_invweight0[self.tdn] = w
        m.tendon_solref_lim[self.tdn] = (-k, -2.0 * math.sqrt(k))

    def _read_tension(self) -> None:
        """Tension (N) of the held tendon: the force of its limit constraint."""
        d = self.d
        T = 0.0
        if self.steer_on and d.nefc:
            rows = np.nonzero((d.efc_type[:d.nefc] == self._lim_tendon)
                              & (d.efc_id[:d.nefc] == self.tdn))[0]
            if rows.size:
                T = max(float(np.sum(d.efc_force[rows])), 0.0)
        self.T = T
        self.max_tension = max(self.max_tension, T)

    def _stretch(self) -> float:
        """m, stretch of the held tendon: ``sum_i c_i (l(q_i) - l(0)) + pull`` (> 0 taut)."""
        c = self._coupling()
        x = float(np.sum(c * (self._passage(self.joint_angles()) - self._passage(0.0))))
        return x + self.tendon_pull

    def _apply_loads(self, fric: bool = True) -> None:
        """Dead loads on the body: the FJM channel friction of
        the FJMs sliding through the body now (force at the joint contact point plus
        the couple of the channel's lateral offset, as in the quasi-static model);
        friction direction -1 = the body moves forward over the FJM."""
        d = self.d
        if fric:
            self._fric[:] = 0.0
            if self.sliders:
                self._friction_into(self._fric)
        d.qfrc_applied[:] = self._fric
        if np.any(self.Kt > 0.0):
            tau = self._rail_tip_torque(self.joint_angles())
            d.qfrc_applied[self.va] += tau
            d.qfrc_applied[self.vb] += tau

    def _rail_tip_torque(self, q) -> np.ndarray:
        """(N,) torque (N m) of the rail tips' dead-band springs at joint bends ``q``
        (rad): ``-dE/dq`` of ``E = 1/2 Kt (sp(x - d)^2 + sp(-x - d)^2)``, ``x = q - Qt``,
        ``sp`` the C1 positive part (1e-3 rad), exactly the quasi-static model's term
        (planner.mechanics.chain, docs/mechanics.md "rail tip play").  Applied to both
        hinges of a joint (theta = a + b: virtual work tau d theta)."""
        from .mechanics.chain import smooth_pos as sp
        from .mechanics.chain import smooth_pos_d as spd
        x = np.asarray(q, float) - self.Qt
        eps = 1e-3
        gp, gm = x - self.Dt, -x - self.Dt
        return -self.Kt * (sp(gp, eps) * spd(gp, eps) - sp(gm, eps) * spd(gm, eps))

    def _friction_into(self, out: np.ndarray) -> None:
        """Add the generalised forces of the FJM channel friction to ``out`` (nv,)."""
        d = self.d
        q = self.joint_angles()
        bend = np.abs(q)
        jv = np.arange(self.N) + 1.0
        dep = self.deployed_mask()
        rho = self.spec.fjm_radial
        r = self.spec.cap_radius
        N = self.N
        s_d = np.zeros(N)           # coefficient of u_j (heading distal of joint j)
        s_p = np.zeros(N)           # coefficient of u_{j+1} (heading proximal of joint j)
        mom = np.zeros(N)
        per_joint = fjm_friction_force(self.spec, self.mech, bend)   # same for every FJM
        for i, direction in self.sliders:
            f = self.fjms[i]
            span = np.clip(jv + f.ext, 0.0, 1.0) * dep
            mag = span * self.fric_scale * per_joint
            mom += -rho * math.cos(f.azimuth) * direction * mag
            if self.st.fjm_string:
                # the FJM is a string in its channel (M3, planner.mechanics.ftl.
                # _friction_loads): the friction m_j it meets at joint j adds to its axial
                # force proximally, S_prox = S_dist - direction m_j (tension > 0), S = 0
                # beyond its tip (head first: the joints before j are distal); on the body
                # at joint j: S_dist u_j - S_prox u_{j+1} (friction along the body plus
                # the push on the channel at the bend: a compressed FJM outwards, a
                # tensioned rail inwards)
                dist = -direction * (np.cumsum(mag) - mag)
                s_d += dist
                s_p += dist - direction * mag
            else:
                # M2: friction along the body (u_j) only, plus the capstan push P_j |q_j|
                # outwards during an extension
                s_d += direction * mag
                if direction > 0:
                    comp = np.cumsum(mag) - mag
                    s_d -= comp
                    s_p -= comp
        base_u = d.xmat[self.body_base].reshape(3, 3)[:, 0]
        heads = d.xmat[self.body_seg].reshape(N, 3, 3)[:, :, 0]
        for j in np.nonzero((s_d != 0.0) | (s_p != 0.0) | (mom != 0.0))[0]:
            u_p = heads[j + 1] if j + 1 < N else base_u
            Rr = d.xmat[self.body_roll[j]].reshape(3, 3)
            contact = d.xpos[self.body_roll[j]] + r * Rr[:, 0]
            self.mj.mj_applyFT(self.m, d, s_d[j] * heads[j] - s_p[j] * u_p,
                               np.array([0.0, 0.0, mom[j]]), contact,
                               int(self.body_seg[j]), out)

    # ---- stepping and recording ------------------------------------------
    def _check(self) -> None:
        d = self.d
        bad = {name: int(d.warning[int(getattr(self.mj.mjtWarning, name))].number)
               for name in _FATAL_WARNINGS}
        bad = {k: v for k, v in bad.items() if v}
        finite = bool(np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
                      and np.all(np.abs(d.qacc) < 1e10))
        if d.time < self._last_time - 1e-12:      # MuJoCo reset the state (belt and braces:
            bad["time went back (reset)"] = 1     # autoreset is disabled in the MJCF)
        self._last_time = float(d.time)
        if bad or not finite:
            raise TwinInstabilityError(
                f"MuJoCo replay became unstable at t = {d.time:.3f} s during "
                f"'{self.kind}' of cycle {self.cycle + 1}: warnings {bad or 'none'}"
                f"{'' if finite else ', non-finite state'}; try a smaller time step "
                "(TwinSettings.timestep) or a slower replay.", warnings=bad,
                time=float(d.time), step=self.kind)

    def contact_forces(self) -> tuple[np.ndarray, float]:
        """((n_rings, N) normal force of each segment on each ring, N; total normal force
        on walls and rings, N) in the current state."""
        d = self.d
        F = np.zeros((self.n_rings, self.N))
        tot = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if self.geom_guide[g1] or self.geom_guide[g2]:
                continue
            self.mj.mj_contactForce(self.m, d, i, self._buf)
            fn = max(0.0, float(self._buf[0]))
            tot += fn
            if fn > 0.01 and -c.dist > self.max_penetration:     # loaded contacts only
                self.max_penetration = float(-c.dist)
            ring = max(self.geom_ring[g1], self.geom_ring[g2])
            seg = max(self.geom_seg[g1], self.geom_seg[g2])
            if ring >= 0 and seg >= 0:
                F[ring, seg] += fn
        return F, tot

    def poles(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) proximal and (N, 3) distal poles of every segment, m (world)."""
        d = self.d
        return d.xpos[self.body_seg].copy(), d.site_xpos[self.site_tip].copy()

    def _record(self) -> None:
        prox, dist = self.poles()
        F, tot = self.contact_forces()
        self.records.append(TwinRecord(
            float(self.d.time), self.kind, 0, self._weight, F, None, prox, dist,
            self.joint_angles(), self.base_slots(), tot, self.T,
            tuple(f.jammed for f in self.fjms), tuple(f.ext for f in self.fjms)))

    def finish_records(self) -> None:
        """Phase and passing mask of every record (vectorised, after the run): the phase
        from the tip's route arc length (1 + rings after the first whose thickness the
        tip has entered), passing = the ring lies between the segment's poles (+- half
        its thickness) along the route, both as in the quasi-static model."""
        R = self.records
        if not R:
            return
        prox = np.array([r.prox for r in R])
        dist = np.array([r.dist for r in R])
        T, N = prox.shape[:2]
        s_p = _project_s(self._route, prox.reshape(-1, 3)).reshape(T, N)
        s_d = _project_s(self._route, dist.reshape(-1, 3)).reshape(T, N)
        cps = self.problem.checkpoints
        phase = 1 + sum((s_d[:, 0] >= cp.s - 0.5 * float(cp.thickness)).astype(int)
                        for cp in cps[1:])
        dep = (np.array([r.inserted for r in R])[:, None] - 1.0 - np.arange(N)[None, :]) \
            > -1e-6
        for t, r in enumerate(R):
            r.phase = int(phase[t])
            passing = np.zeros((len(cps), N), dtype=bool)
            for k, cp in enumerate(cps):
                h = 0.5 * float(cp.thickness)
                passing[k] = (s_p[t] - h <= cp.s) & (cp.s <= s_d[t] + h) & dep[t]
            r.passing = passing

    def step(self, n: int, on_step=None) -> None:
        """Advance the physics by ``n`` steps, calling ``on_step(k)`` before each."""
        mj = self.mj
        for k in range(n):
            if on_step is not None:
                on_step(k)
            self._tendon_update()
            self._apply_loads(fric=(k % 4 == 0))
            mj.mj_step(self.m, self.d)
            self._read_tension()
            self._steps += 1
            if self._steps % self.st.sample_every == 0:
                self._record()
            if k % 5 == 0:
                self._check()
        self._check()

    def _nsteps(self, duration: float) -> int:
        return max(1, int(round(duration / self.m.opt.timestep)))

    def _run(self, kind: str, sim_duration: float, real_duration: float, on_step=None):
        n = self._nsteps(sim_duration)
        self.kind = kind
        n_samples = max(1, n // self.st.sample_every)
        self._weight = float(real_duration) / n_samples
        self.step(n, on_step)
        self._weight = 0.0

    def _wall_friction(self, on: bool) -> None:
        """Switch the Coulomb friction of every wall and ring contact on (``mu_wall``)
        or off.  The quasi-static model has wall friction only while the base advances
        (docs/mechanics.md, "wall friction"); ``TwinSettings.wall_friction_always`` keeps
        it on in every step (static friction then holds the body where the advance left
        it)."""
        mu = float(self.params.wall_friction) if on else 0.0
        self.m.geom_friction[self._fric_geoms, 0] = mu

    # ---- primitive actions (paper Fig. 1 A2) ------------------------------
    def settle(self, duration: float | None = None) -> None:
        """Quasi-static settling after a step (zero time weight)."""
        self._run(self.kind + " settle", self.st.settle_time if duration is None else duration,
                  0.0)

    def release(self, i: int) -> None:
        """Vent FJM ``i`` (0-based): it becomes soft and forgets its shape."""
        f = self.fjms[i]
        f.jammed = False
        f.rail_v = np.zeros(0)
        f.rail_q = np.zeros(0)
        self.update_springs()
        self._run("release", self.st.switch_time, self.mech.switch_time)
        self.settle()

    def jam(self, i: int) -> None:
        """Vacuum FJM ``i``: it captures the current angles of the joints it spans."""
        f = self.fjms[i]
        q = self.joint_angles()
        v = np.arange(self.N) + 1.0 + f.ext
        keep = v > 1e-9
        vv, qq = v[keep], q[keep]
        order = np.argsort(vv)
        vv, qq = vv[order], qq[order]
        if vv.size:     # straight tail between the FJM tip and the first spanned joint
            vv = np.concatenate([[vv[0] - 1.0], vv])
            qq = np.concatenate([[0.0], qq])
        f.rail_v, f.rail_q = vv, qq
        f.jammed = True
        f.set = 0.0
        n = self._nsteps(self.st.jam_ramp_time)

        def on_step(k):               # the FJM stiffens gradually (the syringe's ~2 s)
            if k % 4 == 0 or k == n - 1:
                f.set = min(1.0, (k + 1) / n)
                self.update_springs()

        self._run("jam", n * self.m.opt.timestep, self.mech.switch_time, on_step)
        f.set = 1.0
        self.update_springs()
        self.settle()

    def advance(self, slots: int, rails=()) -> None:
        """Advance the base by ``slots`` segment lengths (smooth ramp).  FJMs in ``rails``
        (jammed, 0-based) stay put in the world (retracted at the base speed, paper step 2)
        and the body slides over them (friction); the others ride with the body."""
        n = self._nsteps(abs(slots) * self.st.advance_time)
        a0 = self.base_target
        b0 = self.base_slots()
        ext0 = [f.ext for f in self.fjms]
        fixed = list(rails)
        self.sliders = [(i, -1.0) for i in fixed]

        def on_step(k):
            s = 0.5 - 0.5 * math.cos(math.pi * (k + 1) / n)
            self.fric_scale = _coulomb_ramp(k, n)
            self.base_target = a0 + s * slots * self.L
            self.d.ctrl[self.base_act] = self.base_target
            moved = self.base_slots() - b0
            for i in fixed:
                self.fjms[i].ext = ext0[i] - moved
            if k % 4 == 0:
                self.update_springs()
                self._update_guide()

        self._wall_friction(True)
        self._run("advance", n * self.m.opt.timestep,
                  slots * self.L / self.mech.base_speed, on_step)
        self._wall_friction(self.st.wall_friction_always)
        self.sliders = []
        short = (a0 + slots * self.L) - float(self.d.qpos[self.slide_q])
        if abs(short) > 0.05 * self.L:
            self.stalls.append((self.cycle + 1, float(short)))
        self.inserted += slots
        for i in fixed:
            self.fjms[i].ext = ext0[i] - slots      # exactly one slot per slot advanced
        self.update_springs()
        self._update_guide()
        self.settle()

    def extend(self, i: int, target_ext: float = 0.0) -> None:
        """Move FJM ``i`` (released) to tip position ``target_ext`` slots (0 = head tip);
        its friction in the bent channels drags the body along."""
        f = self.fjms[i]
        e0 = f.ext
        dist = target_ext - e0
        if abs(dist) < 1e-9:
            return
        n = self._nsteps(abs(dist) * self.st.extend_time)
        self.sliders = [(i, 1.0 if dist > 0 else -1.0)]

        def on_step(k):
            f.ext = e0 + dist * (0.5 - 0.5 * math.cos(math.pi * (k + 1) / n))
            self.fric_scale = _coulomb_ramp(k, n)
            if k % 4 == 0:
                self.update_springs()

        self._run("extend", n * self.m.opt.timestep,
                  abs(dist) * self.L / self.mech.fjm_speed, on_step)
        self.sliders = []
        f.ext = target_ext
        self.update_springs()
        self.settle()

    def steer(self, signed_target: float, k: int) -> None:
        """Tendon steer of the ``k`` head joints towards (1 - steer_error) *
        ``signed_target`` rad (length control, :meth:`_steer_length`)."""
        e = float(self.mech.steer_error)
        self._steer_length((1.0 - e) * float(signed_target), int(k))

    def _steer_length(self, target: float, k: int) -> None:
        """Length-controlled steer (the quasi-static model's law): the motor draws the
        tendon of the bend side in by the eq. (1) length change that takes the ``k`` head
        joints from their current angles to ``target``, starting from the tendon just taut
        at the current shape; the achieved bend follows from the physics.  A straight
        target needs no tendon in FJM mode; tendon-only keeps holding the body."""
        self.steer_k = int(k)
        if abs(target) <= 1e-12:
            # a straight head needs no new pull: FJM mode leaves both tendons loose,
            # tendon-only keeps the held tendon's length as it is (its motor holds it)
            if self.mode == "fjm" or not self.steer_on:
                self.steer_on = False
                self.T = 0.0
            self.update_springs()
            self._run("steer", self.st.steer_time, self.mech.steer_time)
            self.settle()
            return
        sigma = 1.0 if target >= 0 else -1.0
        if sigma != self.sigma:
            self.T = 0.0
        self.sigma = sigma
        q = self.joint_angles()
        qa = q.copy()
        qa[: self.steer_k] = target
        c = self._coupling()
        l0 = self._passage(0.0)
        pull_end = -float(np.sum(c * (self._passage(qa) - l0)))
        pull_taut = -float(np.sum(c * (self._passage(q) - l0)))
        # the motor moves at a finite speed: from the current tension (or just taut) to
        # the final pull
        start = self.tendon_pull if (self.steer_on and self.T > 0.0) else pull_taut
        self.steer_on = True
        self.update_springs()
        servo = self.mode == "fjm" and self.st.steer_servo
        n = self._nsteps(self.st.steer_time * (2.0 if servo else 1.0))
        n_ramp = max(1, int((0.35 if servo else 0.7) * n))
        kk = max(1, min(self.steer_k, int(self.deployed_mask().sum())))
        tmax = float(getattr(self.mech, "tendon_max_tension", math.inf))
        r, alpha = self.spec.cap_radius, self.spec.tendon_polar

        hold = {"capped": False}
        every = max(1, int(round(0.025 / float(self.m.opt.timestep))))   # 25 ms

        def on_step(i):
            if i < n_ramp:
                if servo and (hold["capped"] or self.T > tmax):
                    hold["capped"] = True         # the cap stops the motor's ramp
                    return
                self.tendon_pull = start + (pull_end - start) * (i + 1) / n_ramp
                return
            if not servo or (i - n_ramp) % every:
                return
            # FJM mode (the quasi-static model's M3 drive, docs/mechanics.md "tendon
            # drive"): every 25 ms the motor corrects the pull until the head joints' mean
            # reaches the command, the tension capped at tendon_max_tension: a sampled
            # servo (the body settles in between), its gain scaled by the head's eq. (1)
            # arm so that it stays stable near 15 deg, where the arm vanishes
            qh = float(np.mean(self.joint_angles()[:kk]))
            short = sigma * (target - qh)                      # > 0: bend further
            if self.T > tmax:
                self.tendon_pull -= 0.5 * (self.T - tmax) / float(self.mech.k_tendon)
            elif self.T >= tmax * (1 - 1e-3) and short > 0:
                return
            else:
                arm = max(r * math.sin(alpha - 0.5 * sigma * qh), 1e-4)
                self.tendon_pull += self.st.servo_gain * arm * short

        self._run("steer", n * self.m.opt.timestep, self.mech.steer_time, on_step)
        if not servo:
            self.tendon_pull = pull_end
        self.settle()

    def slack(self) -> None:
        """Tendons go loose (Sec. III-C)."""
        self.steer_on = False
        self.T = 0.0
        self.update_springs()
        self._run("slack", self.st.switch_time, self.mech.steer_time)
        self.settle()


def _coulomb_ramp(k: int, n: int, v_eps: float = 0.2) -> float:
    """Regularised Coulomb friction factor ``tanh(v / v_eps)`` for step ``k`` of a
    smooth (cosine-profile) move of ``n`` steps, ``v`` = speed / peak speed: the sliding
    friction builds up as the move starts and fades as it stops (no impulsive load)."""
    return math.tanh(math.sin(math.pi * (k + 0.5) / n) / v_eps)


def _project_s(route, pts, chunk: int = 4096) -> np.ndarray:
    """Route arc length (m) of the nearest route point of each of ``pts`` (M, 3), plus
    the tangential offset from it."""
    s_route, p_route, t_route = route
    pts = np.atleast_2d(pts)[:, :2]
    out = np.empty(len(pts))
    P = p_route[:, :2]
    for a in range(0, len(pts), chunk):
        x = pts[a: a + chunk]
        d2 = ((x[:, None, :] - P[None, :, :]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        out[a: a + chunk] = s_route[k] + ((x - P[k]) * t_route[k]).sum(1)
    return out


def _route_s(problem, ds: float = 0.001):
    """(s (M,), points (M, 3), unit tangents (M, 2)) of the reference route, for
    arc-length look-ups."""
    try:
        s, pts, _ = problem.centreline(ds=ds)
        s, pts = np.asarray(s, float), np.asarray(pts, float)
    except NotImplementedError:
        s = np.concatenate([np.asarray(c.s, float) for c in problem.channels])
        pts = np.concatenate([np.asarray(c.points, float) for c in problem.channels])
    t = np.gradient(pts[:, :2], axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-15)
    return s, pts, t


# ---------------------------------------------------------------------------
# Replay of FTL cycles
# ---------------------------------------------------------------------------
def signed_bends(bends, directions=None) -> np.ndarray:
    """2D signed bends (n,) rad from magnitudes and directions (gamma 0 = left, pi = right)."""
    b = np.asarray(bends, float)
    if directions is None:
        return b.copy()
    return b * np.cos(np.asarray(directions, float))


def _strategy_order(strategy: str, fjm_count: int = 4) -> tuple:
    s = str(strategy).upper()
    if not (s.startswith("ES") and s[2:].isdigit() and 1 <= int(s[2:]) <= fjm_count):
        raise BadInputError(f"unknown extension strategy {strategy!r}: use ES1..ES{fjm_count}.")
    k = int(s[2:])
    return tuple(((k - 1 + i) % fjm_count) + 1 for i in range(fjm_count))


def default_cycles(kappa, strategy: str = "ES1", fjm_count: int = 4):
    """One slot per cycle steered to the path bend (the paper's reference execution)."""
    from .schedule import Cycle  # noqa: PLC0415
    order = _strategy_order(strategy, fjm_count)
    return [Cycle(segments=1, bend=abs(float(k)), direction=0.0 if k >= 0 else math.pi,
                  fjm_order=order) for k in np.asarray(kappa, float)]


def run_cycles(sim: TwinSim, cycles, mode: str, progress=None) -> None:
    """Drive ``sim`` through FTL ``cycles`` (paper Fig. 1 A2; docs/mechanics.md "The cycle").

    FJM mode per cycle: release the first FJM (it rides along); advance the base while
    the jammed FJMs stay in the world as rails; steer the new head; jam the first FJM;
    slacken the tendons; for each other FJM: release, extend to the head, jam.
    Tendon-only mode: the FJMs stay vented and ride along; advance (the motor keeps the
    tendon length, so the held tendon keeps bending the body), then draw the tendon in
    for the new head.
    """
    fjm = mode == "fjm"
    sim.mode = mode
    for i, f in enumerate(sim.fjms):
        f.ext = 0.0
        # tendon-only (Sec. V-B "without activating the FJMs"): the four FJMs stay vented
        # and ride along (k_body + 4 k_jammed / ratio, rest straight), as in the
        # quasi-static model
        f.inserted = True
        f.jammed = False
        if fjm:
            sim.kind = "start"
            sim.jam(i)
    sim.update_springs()
    sim.kind = "start"
    sim.settle()
    for ci, cyc in enumerate(cycles):
        sim.cycle = ci
        k = int(cyc.segments)
        if sim.inserted + k > sim.N:
            raise BadInputError(
                f"cycle {ci + 1} advances the body to {sim.inserted + k} slots, more than its "
                f"{sim.N} segments; fix the plan's cycles.")
        target = float(cyc.bend) * math.cos(float(cyc.direction))
        if not fjm:
            sim.advance(k, rails=())
            sim.steer(target, k)
        else:
            order = [int(i) - 1 for i in cyc.fjm_order]
            if sorted(order) != list(range(len(sim.fjms))):
                raise BadInputError(f"cycle {ci + 1}: fjm_order {tuple(cyc.fjm_order)} must be "
                                    f"a permutation of 1..{len(sim.fjms)} in FJM mode.")
            first = order[0]
            sim.release(first)                                              # step 1
            sim.advance(k, rails=[i for i in range(len(sim.fjms))
                                  if i != first and sim.fjms[i].jammed])   # step 2
            sim.steer(target, k)                                            # step 3
            sim.jam(first)                                                  # step 4
            sim.slack()
            for i in order[1:]:                                             # steps 5-8
                sim.release(i)
                sim.extend(i, 0.0)
                sim.jam(i)
        if progress:
            progress(f"twin cycle {ci + 1}/{len(cycles)} (t = {sim.d.time:.2f} s)")


def filter_records(records, window: float) -> np.ndarray:
    """(T, n_rings, N) ring forces of ``records`` after a centred moving average of
    ``window`` s (samples are equally spaced in simulated time)."""
    F = np.array([r.ring_force for r in records])
    if len(records) < 3 or window <= 0:
        return F
    dt = float(np.median(np.diff([r.time for r in records])))
    k = max(1, int(round(window / max(dt, 1e-12))))
    if k <= 1:
        return F
    kern = np.ones(k) / k
    flat = F.reshape(len(F), -1)
    pad = np.pad(flat, ((k // 2, k - 1 - k // 2), (0, 0)), mode="edge")
    out = np.empty_like(flat)
    for c in range(flat.shape[1]):
        out[:, c] = np.convolve(pad[:, c], kern, mode="valid")
    return out.reshape(F.shape)


@dataclass
class TwinResult:
    """Outcome of a MuJoCo replay.

    status : "ok" | "unstable" (a MuJoCo warning fired: no forces) | "stalled" (the base
        could not complete an advance).
    mode, strategy : as replayed (strategy None in tendon-only mode).
    forces : {checkpoint: {"phase1": N | 0.0 | None, ...}} (DESIGN.md / Table II shape,
        from the filtered ring forces, aggregated by :func:`planner.metrics.force_table`).
    metrics : {"tip_error_m", "shape_deviation_pct", "peak_wall_force_n",
        "mean_wall_force_n", "peak_ring_force_n"}.
    records : list of :class:`TwinRecord` (ring forces filtered).
    timings : wall-clock s {"build", "replay"}; diagnostics : dict.
    """

    status: str
    mode: str
    strategy: str | None
    forces: dict
    metrics: dict
    records: list
    timings: dict
    diagnostics: dict

    def forces_mn(self) -> dict:
        from .metrics import table_to_mn  # noqa: PLC0415
        return table_to_mn(self.forces)

    def to_json(self) -> dict:
        """The ``jsnake simulate --json`` shape (as the quasi-static Prediction, plus
        ``engine`` and timings)."""
        return {"engine": "mujoco", "status": self.status, "mode": self.mode,
                "strategy": self.strategy, "forces_mN": self.forces_mn(),
                "metrics": json_safe(self.metrics),
                "timings_s": {k: round(v, 3) for k, v in self.timings.items()},
                "diagnostics": json_safe(self.diagnostics)}


def make_sim(problem, params: TwinParams | None = None, settings: TwinSettings | None = None,
             segment_count: int | None = None) -> TwinSim:
    """A fresh :class:`TwinSim` for ``problem`` (body fully retracted behind the entry)."""
    return TwinSim(problem, params or params_from_mechanics(), settings or TwinSettings(),
                   segment_count=segment_count)


def simulate(problem, bends=None, directions=None, cycles=None, mode: str = "fjm",
             strategy: str | None = "ES1", params=None, *, settings: TwinSettings | None = None,
             wall_friction: float | None = None, progress=None) -> TwinResult:
    """Replay an FTL execution in MuJoCo and measure the ring forces.

    Same call shape as :func:`planner.mechanics.simulate`.

    Parameters
    ----------
    problem : 2D :class:`~planner.problem.Problem`.
    bends, directions : (n,) rad per path joint (default: ``problem.reference_bends()``).
    cycles : list of :class:`planner.schedule.Cycle` (default: one slot per cycle with
        the ``strategy``'s FJM order).
    mode : "fjm" (FJM-assisted) or "tdcr" (tendon-only).
    params : :class:`TwinParams` or a MechanicsParams (default: the calibrated file).
    settings : :class:`TwinSettings`; wall_friction : used when ``params`` is not a
        TwinParams.

    Returns a :class:`TwinResult`; status "unstable" (with the MuJoCo warning in
    ``diagnostics``) if the physics went wrong -- never silently wrong numbers.
    """
    if mode not in ("fjm", "tdcr"):
        raise BadInputError(f"mode must be 'fjm' or 'tdcr', not {mode!r}.")
    st = settings or TwinSettings()
    if not isinstance(params, TwinParams):
        params = params_from_mechanics(params, wall_friction=wall_friction)
    if bends is None:
        kappa = np.asarray(problem.reference_bends(), float)
        if kappa.ndim != 1:
            raise BadInputError(f"{problem.file or problem.name}: the twin needs planar "
                                "(signed) bends; this problem's reference bends are 3D.")
    else:
        kappa = signed_bends(bends, directions)
    spec = problem.robot
    if cycles is None:
        cycles = default_cycles(kappa, strategy or "ES1", spec.fjm_count)
    total = sum(int(c.segments) for c in cycles)
    if total > spec.segment_count or any(int(c.segments) < 1 for c in cycles):
        raise BadInputError(
            f"the cycles advance {total} segments in all; the robot has "
            f"{spec.segment_count} and every cycle must advance at least 1.")
    if mode == "fjm" and strategy is None:
        strategy = f"ES{cycles[0].fjm_order[0]}"
    t0 = time.perf_counter()
    sim = make_sim(problem, params, st)
    t1 = time.perf_counter()
    diag = {"params": params.source, "timestep_s": st.timestep, "wall_boxes":
            sim.layout.wall_count, "wall_friction": params.wall_friction,
            "ring_names": [cp.name for cp in problem.checkpoints]}
    status = "ok"
    try:
        run_cycles(sim, cycles, mode, progress)
    except TwinInstabilityError as exc:
        status = "unstable"
        diag["error"] = exc.message
        diag.update(exc.diagnostics)
    t2 = time.perf_counter()
    sim.finish_records()
    recs = sim.records
    filt = filter_records(recs, st.filter_window)
    for r, f in zip(recs, filt, strict=True):
        r.ring_force = f
    from .metrics import force_table  # noqa: PLC0415
    names = [cp.name for cp in problem.checkpoints]
    table = force_table(names, [r for r in recs if r.duration > 0],
                        float(params.mech.nt_threshold), n_phases=max(3, len(names))) \
        if status != "unstable" else {}
    mets = _metrics(problem, sim, recs, kappa, total)
    if sim.stalls and status == "ok":
        status = "stalled"
        diag["error"] = ("the base could not complete an advance (the body jammed in the "
                         f"channel): cycle, shortfall m = {sim.stalls}")
    diag.update({"max_penetration_mm": round(1000 * sim.max_penetration, 4),
                 "max_tension_n": round(sim.max_tension, 4),
                 "tendon_saturated": sim.max_tension >= st.tendon_max - 1e-9})
    diag.update({"sim_time_s": float(sim.d.time), "steps": sim._steps,
                 "samples": len(recs),
                 "final_bends_deg": [round(float(x), 3) for x in
                                     np.degrees(sim.joint_angles()[:total][::-1])]})
    return TwinResult(status=status, mode=mode, strategy=strategy if mode == "fjm" else None,
                      forces=table, metrics=mets, records=recs,
                      timings={"build": t1 - t0, "replay": t2 - t1}, diagnostics=diag)


def _metrics(problem, sim: TwinSim, recs, kappa, total) -> dict:
    """Final tip error and shape deviation against the planned chain, wall-force stats."""
    from . import metrics as _m  # noqa: PLC0415
    from .kinematics import planar_forward_kinematics  # noqa: PLC0415
    spec = problem.robot
    e = problem.entry
    d = np.asarray(e.direction, float)
    fk = planar_forward_kinematics(spec, np.asarray(kappa[:total], float),
                                   entry_xy=np.asarray(e.position, float)[:2],
                                   entry_heading=math.atan2(d[1], d[0]))
    planned = fk.points[:, :2]
    if not recs:
        return {}
    last = recs[-1]
    body = np.vstack([last.prox[:total][::-1, :2], last.dist[:1, :2]])
    w = np.array([max(r.duration, 0.0) for r in recs])
    wf = np.array([r.wall_force for r in recs])
    lam = float("nan")
    try:
        lam = _lambda_ftl(problem, recs, total)
    except Exception:  # noqa: BLE001 - a metric must not sink the replay
        pass
    return {
        "lambda_ftl": lam,
        "tip_error_m": _m.tip_error(body[-1], planned[-1]),
        "shape_deviation_pct": _m.shape_deviation_pct(body, planned, spec.length),
        "peak_wall_force_n": float(wf.max()),
        "mean_wall_force_n": float(np.average(wf, weights=w)) if w.sum() > 0 else 0.0,
        "peak_ring_force_n": float(max(r.ring_force.max() for r in recs)),
    }


def _lambda_ftl(problem, recs, total, window: int = 4, every: int = 10) -> float:
    """lambda_FTL (paper eq. 3) over the last ``window`` segments of extension, from the
    deployed body's rectangles in (a subsample of) the recorded states."""
    from . import metrics as _m  # noqa: PLC0415
    e = np.asarray(problem.entry.position, float)[:2]
    dvec = np.asarray(problem.entry.direction, float)[:2]
    start = max(0.0, recs[-1].inserted - window)
    sel = [r for r in recs if r.inserted >= start - 1e-9]
    sel = sel[::every] + [sel[-1]]
    seq = []
    L = problem.robot.segment_length
    for r in sel:
        rects = []
        for j in range(len(r.prox)):
            p, q = r.prox[j, :2], r.dist[j, :2]
            a, b = float((p - e) @ dvec), float((q - e) @ dvec)
            if b <= 1e-9 or r.inserted - 1.0 - j < -1.0:
                continue
            h = math.atan2(q[1] - p[1], q[0] - p[0])
            if a < 0.0:                      # straddles the entry: the part beyond it
                rects.append([e[0], e[1], h, min(L, b)])
            else:
                rects.append([p[0], p[1], h, L])
        if rects:
            seq.append(np.asarray(rects, float))
    return _m.lambda_ftl(seq, problem.robot.diameter)


# ---------------------------------------------------------------------------
# Emulator hook: checkpoint sensors fed by the twin
# ---------------------------------------------------------------------------
class TwinSensors:
    """Emulator sensor model ``model(board_state, t) -> {checkpoint: mN}`` (the
    :class:`hw.emulator.Emulator` interface) whose readings come from a MuJoCo replay.

    The replay runs once, up front (:func:`emulator_sensor_model`).  Each call matches
    the board's state -- base position (mm), which FJMs are jammed, FJM depths (mm) --
    to the nearest recorded twin state at or after the previous match (the board only
    moves forward through a schedule) and returns each ring's filtered total force
    (single-axis sensors: the sum over segments, paper Sec. V-B).  Cheap per call, so
    it can run inside the emulator's firmware thread.
    """

    def __init__(self, result: TwinResult, segment_length: float, n_segments: int):
        self.result = result
        self.names = list(result.diagnostics.get("ring_names") or [])
        recs = result.records
        L_mm = 1000.0 * segment_length
        self.force_mn = np.array([1000.0 * r.ring_force.sum(axis=1) for r in recs]) \
            if recs else np.zeros((0, len(self.names)))
        feats = []
        for r in recs:
            jam = [10.0 * float(j) for j in r.jammed] or [0.0] * 4
            depth = [(e + n_segments) * L_mm for e in r.ext] or [0.0] * 4
            feats.append([r.inserted * L_mm, *jam, *[0.2 * x for x in depth]])
        self.features = np.asarray(feats, float).reshape(len(recs), -1)
        self.L_mm = L_mm
        self._last = 0
        self.lock = None

    def reset(self) -> None:
        """Start matching from the beginning of the replay again (a new execution)."""
        self._last = 0

    def feature(self, board_state: dict) -> np.ndarray:
        pos = board_state.get("positions_mm") or {}
        jam = board_state.get("jammed") or {}
        n = (self.features.shape[1] - 1) // 2 if self.features.size else 4
        f = [float(pos.get("base", 0.0))]
        f += [10.0 * float(bool(jam.get(k, jam.get(str(k), False)))) for k in range(1, n + 1)]
        f += [0.2 * float(pos.get(f"fjm{k}", 0.0)) for k in range(1, n + 1)]
        return np.asarray(f, float)

    def __call__(self, board_state: dict, t: float = 0.0) -> dict:
        if not len(self.features):
            return dict.fromkeys(self.names, 0.0)
        x = self.feature(board_state)
        cand = self.features[self._last:]
        dist = np.abs(cand - x[None, : cand.shape[1]]).sum(axis=1)
        k = self._last + int(np.argmin(dist))
        # never run ahead of the board by more than a little: allow going back to the
        # best match overall if the forward search is far off (a resumed execution)
        if dist.min() > 5.0:
            full = np.abs(self.features - x[None, : self.features.shape[1]]).sum(axis=1)
            k = int(np.argmin(full))
        self._last = k
        return {n: round(float(self.force_mn[k, i]), 3) for i, n in enumerate(self.names)}


def emulator_sensor_model(problem, bends=None, directions=None, cycles=None, *,
                          mode: str = "fjm", strategy: str | None = "ES1", params=None,
                          settings: TwinSettings | None = None,
                          result: TwinResult | None = None) -> TwinSensors:
    """Factory of the emulator's force-reading hook (``Emulator(sensor_model=...)``):
    replays the execution in the twin (or reuses ``result``) and returns a
    :class:`TwinSensors`.  Arguments as :func:`simulate`.  Raises BadInputError if the
    twin extra is missing; ExecutionError (exit 1) if the replay went unstable or the
    base stalled (no trustworthy readings: nothing is executed)."""
    if result is None:
        result = simulate(problem, bends, directions, cycles, mode=mode, strategy=strategy,
                          params=params, settings=settings)
    if result.status in ("unstable", "stalled"):
        why = result.diagnostics.get("error") or "see the replay's diagnostics"
        what = "was unstable" if result.status == "unstable" else "stalled"
        raise ExecutionError(f"{problem.file or problem.name}: the MuJoCo replay for the "
                             f"sensor model {what} ({why}); run 'jsnake simulate --engine "
                             "mujoco' on the plan to see where, or execute without "
                             "--sensors twin.")
    result.diagnostics.setdefault("ring_names", [cp.name for cp in problem.checkpoints])
    return TwinSensors(result, problem.robot.segment_length, problem.robot.segment_count)
