"""Segment-constrained path search with OMPL (control-based, one propagation step = one segment).

What is searched
----------------
A path for an FTL robot is the shape the body takes when its tip reaches the goal:
``n <= robot.segment_count`` slots, slot 0 starting at the entry pose, each joint's bend
``theta_k <= problem.bend_limit`` (10 deg gentle, 15 deg sharp), every segment capsule
(radius = body radius) clear of every wall by ``problem.margin``, and the tip (distal pole
of the last slot) within ``goal.tolerance`` of the goal.  Because the body follows the
tip, every intermediate FTL shape is a prefix of this one, so the final shape being
collision-free makes the whole insertion collision-free.

Formulation
-----------
*Control-based planning with the exact chain as the propagator* (``ompl.control``):

* state = pose of the last placed slot in a ``RealVectorStateSpace``: distal pole
  position, segment axis ``e3`` (and, in 3D, ``e1``: rolling caps add no twist, so the
  frame is carried exactly) scaled by the segment length (15 deg of heading counts like
  3.9 mm in OMPL's distance), and the slot count ``k`` (1 mm per slot) so no branch uses
  more slots than the robot has;
* control ``u`` in [-1, 1] (2D) or [-1, 1]^2 (3D): a deviation ``2 lim u^3`` (per
  component) from a *pure-pursuit* bend that points the next segment at the route point
  one segment ahead of the nearest route point, clipped to the bend limit (the disc
  ``|b| <= lim`` in 3D).  ``u = 0`` follows the route; ``|u| = 1`` reaches any bend, so
  obstacles and chambers can still be explored.  A control is applied for 1..8
  consecutive joints (``MAX_CONTROL_STEPS``);
* the propagator is the rolling-cap recurrence of :func:`planner.kinematics.
  forward_kinematics` (``P_{k+1} = D_k + gap(theta) n``, ``D_{k+1} = P_{k+1} + L e3'``);
  it checks the new segment's capsule and writes NaN into the result when it is closer
  than the margin to a wall (OMPL checks only step states, not chords, so the check must
  live in the propagator).  The path's bends are recovered by replaying its controls.

So every tree edge is a piece of a physically realisable chain: bends are within the
limit *by construction*, not after a discretisation that can break them.  The
alternative -- a curvature-bounded Dubins / VanaOwen path with ``R = L / theta_max``,
discretised into segments afterwards -- cannot represent the paper's channels, whose
designed bends sit *at* the limit (C-sharp: 8 joints x 15 deg in a tube that leaves
2.0 mm of slack per side after the margin): the OMPL notes measured 15.1-15.2 deg per
joint on discretised Vana/VanaOwen paths at ``R = L / theta``, so ``R`` must be inflated
(~60 mm), and the chain's rolling-cap gaps (0.79 mm per 15 deg joint, 11 joints) shift
the tip by several mm, more than the 2 mm goal tolerance.

*Coarse goal + exact refinement.*  OMPL's goal region is the tip within
``max(3 tol, 6 mm)`` of the goal (an exact solution of that region, never an approximate
one).  A bounded Levenberg-Marquardt refinement then moves the bends (kept within the
limit) to put the tip within ``0.5 tol`` and pushes every axis sample towards
``CENTRE_CLEARANCE`` of clearance beyond the margin (squared deficits, so the worst
samples dominate: where the channel is narrow the body is pulled to the middle) and, if
the goal gives an ``approach`` direction, turns the tip towards it (soft: gastric_3d's
approach error went from 18 deg to 4-11 deg, borescope_3d's to 0.5-3 deg); a step is
accepted only if the exact clearance does not go below the margin.  Finally
:func:`verify_path` checks the result *exactly* with :mod:`planner.kinematics` and
:mod:`planner.geometry`.  If the check fails the search continues (same tree); a path
that fails the check is never returned as exact.  After ``RESTART_PROPAGATIONS``
propagations without a verified path the tree is restarted (budget doubling); the budget
counts propagations, not seconds, so a seed reproduces the run on a loaded machine.
Attempts alternate between the route-guided and the unguided (control = bend) stepper:
a guide that pulls the body back to the route cannot take it round an obstacle lying on
the route (a chamber with a post on the straight line to the goal, EST, 4 seeds: guided
only 0/4 within 10 s, unguided 4/4 in 0.04-0.13 s, alternating 4/4 in 0.19-0.32 s).

Measurements that chose this (2-core shared VM, load 2-6, so +-50 %; medians over the
seeds; full numbers per planner in ``bench/search.md``, from ``jsnake bench search``):

* synthetic C channel at the 15 deg limit, 12 slots, 2 mm slack, oc.RRT, control = bend
  (no guide), steps 1..4: a 2 mm OMPL goal solved 10/10 in 0.30 s (max 3.5 s); goal bias
  0.2: 0.11 s (max 2.2 s); a 6 mm coarse goal + refinement: 0.031 s (max 0.10 s);
  KPIECE1 0.83 s, EST 0.031 s (max 0.44 s).  Scaling the slot count to 1 mm instead of
  1 unit in the state took RRT from 0.56 s to 0.30 s (2 mm goal).
* gastric_3d (25 slots, 3D lumen into a chamber), RRT: unguided 1/3 solved within 10 s
  (steps 1..4, no restarts); pure-pursuit guide: 6/6, median 0.69 s; guide + 1..8 steps
  + restarts: median 0.64-0.89 s (299 propagations) against 1.5 s (7586) with 1..4 steps;
  guided vs unguided (both 1..8 steps + restarts): 0.84 s vs 3.5 s (max 8.7 s),
  405 vs 8686 propagations.  In 2D the guide matters less: c_sharp 0.079 vs 0.092 s,
  s_gentle 0.098 vs 0.152 s (18 vs 60 and 21 vs 336 propagations).
* refinement, minimum clearance beyond the body on c_sharp (the paper's designed chain
  keeps 1.6 mm, i.e. 1.1 mm beyond the 0.5 mm margin): linear deficits 1.0-2.0 mm
  (median 1.5, 8 seeds); squared deficits 1.1-2.0 mm (median 1.7).  Beyond the margin,
  EST, 20 seeds: plain clipping to the bend limit left the worst seed at 0.29 mm (bends
  stuck at the limit); with an active set (bends at the limit whose descent points
  outwards are held) the worst seed keeps 1.20 mm.  gastric_3d, 8 seeds: 0.23 -> 0.58 mm.
* planners (``bench/search.md``, 20 seeds each, three full runs under load 3-6): RRT,
  KPIECE1 and EST solve every shipped problem 20/20 (KPIECE1 19/20 on gastric_3d once);
  2D medians 30-130 ms for all three (CPU 26-43 ms); gastric_3d medians RRT 0.33-0.81 s,
  EST 0.41-0.69 s, KPIECE1 1.5-2.4 s; borescope_3d 0.27-0.82 s for all.  RRT and EST are
  within the run-to-run noise; EST is the default (lowest or equal 2D medians in every
  run, 2-4x fewer propagations than KPIECE1).

*Clearance field.*  :func:`planner.geometry.signed_distance` costs ~75 us per call of 16
points in 2D and ~0.5 ms in 3D (24 tube pieces), too slow for a propagator called 10^3-
10^5 times, so :class:`ClearanceField` samples it on a grid (0.5 mm in 2D, 1.5 mm in 3D)
*lazily*, in blocks around what the tree visits, and interpolates (bi/trilinear).
Interpolation over-estimates the signed distance near union seams of the tube pieces
(measured worst near walls: 0.03 mm in 2D, 0.49 mm in 3D), so where the interpolated
value is within ``FIELD_BAND_*`` of the threshold the propagator asks the geometry module
itself; the exact check afterwards uses the geometry module only.

Determinism: OMPL can be seeded only once per process (``ou.RNG.setSeed`` before any
sampling).  :func:`find_path` therefore runs each search in a forked child process
(``isolate=True``, the default where ``os.fork`` exists), seeded there with ``seed``; the
parent never touches an OMPL random number generator, so ``seed`` reproduces the search
in any process, and no OMPL object outlives the child (no nanobind leak reports).  The
parent calls ``gc.freeze()`` before forking (and the child disables its collector), so the
child does not copy the parent's pages: on s_gentle the forked run went from 102 to 66 ms
wall (in-process 52 ms).
PRM/PRMstar (deadlock with Python goals), FMT (ignores time limits) and the geometric
planners are not offered: this is a control problem.
"""

from __future__ import annotations

import math
import os
import pickle
import time
from dataclasses import dataclass, field

import numpy as np

from . import units
from .errors import InfeasibleProblemError

#: Planners selectable by name (ompl.control).  SST/PDST have no constructor in 2.0.1.
PLANNERS = ("RRT", "KPIECE1", "EST")
DEFAULT_PLANNER = "EST"
DEFAULT_TIME_LIMIT = 10.0
#: extra clearance required in the search beyond the margin (axis sampling error), m
FIELD_SAFETY = 5e-5
FIELD_SAFETY_3D = 5e-5
#: where the interpolated field is within this band of the threshold the propagator asks
#: planner.geometry itself (measured worst field over-estimates near walls: 0.03 mm on the
#: 0.5 mm 2D grids, 0.49 mm on the 1.5 mm 3D grids, at union seams of the tube pieces), m
FIELD_BAND_2D = 1e-4
FIELD_BAND_3D = 7.5e-4
#: refinement pulls every axis sample towards this clearance (m) beyond the margin
CENTRE_CLEARANCE = 0.003
#: samples per segment axis in the propagator (<= 1 mm spacing at L = 15 mm) and in the
#: refinement's centring residuals
AXIS_SAMPLES = 16
REFINE_SAMPLES = 8
#: weight of the optional goal.approach direction in the refinement: a unit-vector error
#: of APPROACH_SCALE (~3 deg) costs as much as 0.1 x the goal tolerance at the tip
APPROACH_SCALE = 0.05
#: the OMPL goal region: tip within max(COARSE_FACTOR * tol, COARSE_MIN) of the goal
COARSE_FACTOR = 3.0
COARSE_MIN = 0.006
#: control u in [-1, 1] -> deviation DEVIATION * lim * u^3 from the pursuit bend
DEVIATION = 2.0
#: a fresh tree (restart) after this many propagations without a verified path; doubles
RESTART_PROPAGATIONS_2D = 1000
RESTART_PROPAGATIONS_3D = 3000
#: a control is applied for 1..MAX_CONTROL_STEPS consecutive joints
MAX_CONTROL_STEPS = 8
GOAL_BIAS = 0.1   # RRT only
#: heading and slot-count scales in the OMPL state (see the module docstring)
SLOT_SCALE = 0.001

__all__ = [
    "PLANNERS", "DEFAULT_PLANNER", "SearchResult", "ClearanceField", "diagnose",
    "verify_path", "find_path", "chain_from_bends",
]


# ============================================================================ results
@dataclass(frozen=True, eq=False)
class SearchResult:
    """Outcome of :func:`find_path` (SI units).

    status : "exact" (verified path), "failed" (no verified path within the time limit)
        or "infeasible" (diagnosed before planning; ``diagnostics["reasons"]``).
    bends : (n,) joint bend magnitudes, rad (joint k at the proximal end of slot k).
    directions : (n,) bend directions gamma, rad in [0, 2 pi) (docs/conventions.md).
    signed_bends : (n,) signed 2D bends, rad (> 0 = left), or None in 3D.
    points : (n+1, 3) on-axis joint points, m (entry first, tip last), from
        :func:`planner.kinematics.forward_kinematics`.
    clearances : (n,) clearance of each segment capsule beyond the body radius, m.
    min_clearance : min of ``clearances``, m (>= problem.margin for an exact path).
    length : body axis length from the entry to the tip, m (segments plus gaps).
    tip_error : distance tip - goal, m.
    planner, seed, time_s : what ran and how long (wall clock, s, including the
        clearance field, planning, refinement and verification).
    diagnostics : dict (iterations, candidates, refinement, violations, ...).
    """

    status: str
    bends: np.ndarray = field(default_factory=lambda: np.zeros(0))
    directions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    signed_bends: np.ndarray | None = None
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    clearances: np.ndarray = field(default_factory=lambda: np.zeros(0))
    min_clearance: float = float("nan")
    length: float = float("nan")
    tip_error: float = float("nan")
    planner: str = DEFAULT_PLANNER
    seed: int = 0
    time_s: float = 0.0
    diagnostics: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "exact"

    @property
    def n(self) -> int:
        return int(len(self.bends))


# ============================================================================ clearance field
class ClearanceField:
    """Lazily sampled grid of :func:`planner.geometry.signed_distance` (m).

    ``problem`` : a Problem.  ``spacing`` : grid step, m (default 0.5 mm in 2D, 1.5 mm in 3D).
    The grid covers the route's bounding box grown by the largest tube radius + 10 mm,
    the chambers and the goal; nodes are computed in blocks of ``block`` nodes per axis
    the first time an interpolation needs them.  Outside the grid the value is -inf.
    """

    def __init__(self, problem, spacing: float | None = None, block: int | None = None):
        from . import geometry

        self.problem = problem
        self.geom = geometry.prepare(problem)
        self.dim = int(problem.dim)
        self.h = float(spacing or (0.0005 if self.dim == 2 else 0.0015))
        self.block = int(block or (16 if self.dim == 2 else 8))
        _, pts, _ = problem.route
        rmax = max([float(np.max(ch.radius)) for ch in problem.channels] + [0.0])
        lo = pts.min(axis=0) - rmax - 0.01
        hi = pts.max(axis=0) + rmax + 0.01
        for ch in problem.chambers:
            ext = _solid_extent(ch)
            lo = np.minimum(lo, ch.center - ext)
            hi = np.maximum(hi, ch.center + ext)
        lo = np.minimum(lo, problem.goal.position - 0.02)
        hi = np.maximum(hi, problem.goal.position + 0.02)
        d = self.dim
        self.lo = lo[:d].copy()
        self.shape = tuple(int(math.ceil((hi[i] - lo[i]) / self.h)) + 2 for i in range(d))
        # 0.0 marks "not computed" (np.zeros maps lazily-zeroed pages: no 16 MB memset);
        # a computed value that is exactly 0.0 is stored as -1e-300
        self.values = np.zeros(self.shape)
        self.nblocks = tuple(int(math.ceil(s / self.block)) for s in self.shape)
        self.done = np.zeros(self.nblocks, dtype=bool)
        self.evaluated = 0
        self._bits = np.array(np.meshgrid(*[[0, 1]] * d, indexing="ij")).reshape(d, -1).T
        self._offs = np.array(np.meshgrid(*[np.arange(self.block)] * d, indexing="ij")).reshape(
            d, -1).T
        self._strides = np.array(self.values.strides, dtype=np.int64) // self.values.itemsize
        self._coff = self._bits @ self._strides
        self._vflat = self.values.reshape(-1)
        self._inv_h = 1.0 / self.h
        self._hi_idx = np.array(self.shape, dtype=np.int64) - 1

    def _fill(self, node_idx: np.ndarray) -> None:
        """Compute every block that contains one of ``node_idx`` (K, dim) ints."""
        flat = np.ravel_multi_index(tuple((node_idx // self.block).T), self.nblocks)
        mark = np.zeros(self.done.size, dtype=bool)
        mark[flat] = True
        mark &= ~self.done.reshape(-1)
        flat = np.nonzero(mark)[0]
        b = np.stack(np.unravel_index(flat, self.nblocks), axis=1)
        b = b[~self.done[tuple(b.T)]]
        if len(b) == 0:
            return
        B = self.block
        nodes = (b[:, None, :] * B + self._offs[None, :, :]).reshape(-1, self.dim)
        keep = np.all(nodes < np.array(self.shape), axis=1)
        nodes = nodes[keep]
        xyz = self.lo[None, :] + nodes * self.h
        if self.dim == 2:
            xyz = np.concatenate([xyz, np.zeros((len(xyz), 1))], axis=1)
        v = self.geom.signed_distance(xyz)
        self.values[tuple(nodes.T)] = np.where(v == 0.0, -1e-300, v)
        self.done[tuple(b.T)] = True
        self.evaluated += len(nodes)

    def __call__(self, points) -> np.ndarray:
        """Interpolated signed distance at points (..., dim) (or (..., 3) in 2D), m."""
        p = np.asarray(points, dtype=float)[..., : self.dim]
        shp = p.shape[:-1]
        p = p.reshape(-1, self.dim)
        f = (p - self.lo) * self._inv_h
        i0 = np.floor(f).astype(np.int64)
        inside = ((i0 >= 0) & (i0 < self._hi_idx)).all(axis=1)
        if not inside.all():
            out = np.full(len(p), -np.inf)
            if inside.any():
                out[inside] = self(p[inside])
            return out.reshape(shp)
        t = f - i0
        idx = (i0 @ self._strides)[:, None] + self._coff[None, :]           # (N, 2^d)
        vals = self._vflat[idx]
        bad = vals == 0.0
        if bad.any():
            nodes = np.stack(np.unravel_index(idx[bad], self.shape), axis=1)
            self._fill(nodes)
            vals = self._vflat[idx]
        T = np.stack([1.0 - t, t], axis=2)                                  # (N, d, 2)
        w = T[:, 0, self._bits[:, 0]]
        for k in range(1, self.dim):
            w = w * T[:, k, self._bits[:, k]]
        return (w * vals).sum(axis=1).reshape(shp)


def _solid_extent(s) -> np.ndarray:
    if s.kind == "sphere":
        return np.full(3, s.radius)
    if s.kind == "box":
        return np.abs(s.rotation) @ s.half_extents
    if s.kind in ("cylinder", "ring"):
        return np.full(3, math.hypot(s.radius, s.half_length))
    if s.kind == "capsule":
        return np.abs(s.b - s.a) / 2 + s.radius + np.linalg.norm(s.b - s.a) / 2
    if s.kind == "mesh" and s.triangles is not None:
        t = s.triangles.reshape(-1, 3)
        return np.maximum(np.abs(t.max(0) - s.center), np.abs(t.min(0) - s.center))
    return np.full(3, 0.05)


# ============================================================================ chain helpers
def _entry_heading(problem) -> float:
    d = problem.entry.direction
    return math.atan2(float(d[1]), float(d[0]))


def chain_from_bends(problem, bends, directions):
    """Forward kinematics of a path in the problem's entry frame.

    bends, directions : (..., n) rad.  Returns :class:`planner.kinematics.FKResult`
    (points (..., n+1, 3) m, frames, poles (..., n, 2, 3), contacts).
    """
    from .kinematics import forward_kinematics

    return forward_kinematics(problem.robot, bends, directions,
                              entry_position=problem.entry.position,
                              entry_rotation=problem.entry.rotation)


def _signed_to_polar(signed):
    s = np.asarray(signed, dtype=float)
    return np.abs(s), np.where(s < 0, math.pi, 0.0)


def _vec_to_polar(bvec):
    b = np.asarray(bvec, dtype=float)
    th = np.hypot(b[..., 0], b[..., 1])
    g = np.mod(np.arctan2(b[..., 1], b[..., 0]), 2 * math.pi)
    return th, np.where(th > 1e-15, g, 0.0)


def _axis_samples(poles, k: int = AXIS_SAMPLES):
    """(..., n, 2, 3) poles -> (..., n, k, 3) points along each segment axis."""
    t = np.linspace(0.0, 1.0, k)[:, None]
    a = poles[..., 0, :][..., None, :]
    b = poles[..., 1, :][..., None, :]
    return a + t * (b - a)


def _path_length(spec, bends) -> float:
    from .kinematics import joint_gap

    n = len(bends)
    return float(n * spec.segment_length + np.sum(joint_gap(spec, np.asarray(bends)[1:])))


# ============================================================================ verification
def verify_path(problem, bends, directions, *, tol_slack: float = 0.0) -> list[str]:
    """Exact check of a discretised path; returns violations (empty = valid).

    bends, directions : (n,) rad.  Checks with :mod:`planner.kinematics` (rolling-cap FK
    from the entry pose) and :mod:`planner.geometry` (capsule clearance sampled at
    <= 0.5 mm and refined): n <= segment_count, every bend <= bend_limit (+1e-9 rad),
    every segment capsule of the body radius clear by >= margin, tip within
    ``goal.tolerance`` (+ ``tol_slack``) of the goal.  Messages are in mm / deg.
    """
    from . import geometry

    bends = np.asarray(bends, dtype=float)
    directions = np.asarray(directions, dtype=float)
    out = []
    spec = problem.robot
    n = len(bends)
    if n == 0:
        return ["the path has no segments"]
    if n > spec.segment_count:
        out.append(f"the path uses {n} slots, more than the robot's {spec.segment_count} "
                   "segments")
    lim = problem.bend_limit
    over = np.nonzero(bends > lim + 1e-9)[0]
    for k in over:
        out.append(f"joint {k} bends {units.rad_to_deg(float(bends[k])):.3f} deg, above the "
                   f"{units.rad_to_deg(lim):.1f} deg limit")
    if not np.all(np.isfinite(bends)) or not np.all(np.isfinite(directions)):
        out.append("the path has non-finite bends")
        return out
    fk = chain_from_bends(problem, bends, directions)
    clr = geometry.segment_clearance(problem, fk.poles[:, 0], fk.poles[:, 1], spec.radius)
    for k in np.nonzero(clr < problem.margin)[0]:
        out.append(f"segment {k} is {units.m_to_mm(float(clr[k])):.3f} mm from a wall, "
                   f"below the {units.m_to_mm(problem.margin):.2f} mm margin")
    err = float(np.linalg.norm(fk.tip - problem.goal.position))
    if err > problem.goal.tolerance + tol_slack:
        out.append(f"the tip is {units.m_to_mm(err):.2f} mm from the goal, beyond the "
                   f"{units.m_to_mm(problem.goal.tolerance):.2f} mm tolerance")
    return out


# ============================================================================ diagnosis
def _needed_bend(spec, radius: float) -> float:
    """Per-joint bend (rad) of a chain whose joint points lie on a circle of ``radius`` m:
    solves ``2 R sin(theta/2) = |L e3 + gap(theta) n|`` (chord between joint points)."""
    from .kinematics import joint_gap

    L = spec.segment_length
    th = 2 * math.asin(min(1.0, L / (2 * radius)))
    for _ in range(30):
        g = float(joint_gap(spec, th))
        chord = math.hypot(L + g * math.cos(th / 2), g * math.sin(th / 2))
        th = 2 * math.asin(min(1.0, chord / (2 * radius)))
    return th


def _turns(problem, ds: float):
    """Maximal runs of the route that turn: (s0, s1, angle rad, mean radius m)."""
    s, pts, tan = problem.centreline(ds=ds)
    dt = np.linalg.norm(np.diff(tan, axis=0), axis=1)
    ang = 2 * np.arcsin(np.clip(dt / 2, 0, 1))
    kappa = ang / np.maximum(np.diff(s), 1e-12)
    curving = kappa > 1.0 / 2.0                 # radius < 2 m counts as a turn
    runs = []
    i = 0
    while i < len(curving):
        if not curving[i]:
            i += 1
            continue
        j = i
        while j < len(curving) and curving[j]:
            j += 1
        total = float(ang[i:j].sum())
        length = float(s[j] - s[i])
        if total > 1e-3:
            runs.append((float(s[i]), float(s[j]), total, length / total, i, j))
        i = j
    return runs, s, pts, tan


def diagnose(problem) -> list[str]:
    """Pre-planning infeasibility diagnoses (empty if none found).  Conservative: each
    reason proves that no path exists for this robot.

    * the free space along the route narrower than the body plus twice the margin
      (width = 2 x signed distance at the centreline, m; messages in mm);
    * a turn that needs more than the bend limit per joint even on the widest arc the
      tube's slack allows (the "racing line" that touches the inner wall at the apex and
      the outer walls of the straight extensions: ``R' = R - w + 2w / (1 - cos(Phi/2))``,
      ``w`` = half the slack; the needed bend from :func:`_needed_bend`);
    * the goal too close to a wall or obstacle for the tip's body capsule;
    * the entry blocked (the entry point closer to a wall than body radius + margin);
    * the route longer than the robot can reach (a lower bound: the route minus what
      corner cutting can save, and the straight line entry -> goal).
    """
    from . import geometry

    spec = problem.robot
    rb = spec.radius
    m = problem.margin
    need = rb + m
    lim = problem.bend_limit
    out: list[str] = []
    mm = units.m_to_mm
    deg = units.rad_to_deg

    runs, s, pts, tan = _turns(problem, ds=0.0005)
    sd = geometry.signed_distance(problem, pts)
    # -- entry blocked
    if sd[0] < need:
        out.append(f"the entry is blocked: the entry point is {mm(float(sd[0])):.2f} mm from "
                   f"a wall, the {mm(spec.diameter):.0f} mm body plus the {mm(m):.2f} mm margin "
                   f"needs {mm(need):.2f} mm")
    # -- narrowing: the body axis crosses every cross-section of the route, so some point
    #    of each cross-section must be >= body radius + margin from the walls; the width
    #    reported is twice the largest signed distance in the cross-section (ignore the
    #    entry point, checked above, and the last body radius before the goal, which the
    #    goal check covers)
    #    Only inside tubes: within a body diameter of a chamber the body may go around, so
    #    a cross-section proves nothing there (and neither does one not closed by walls).
    zone = (s > rb) & (s < s[-1] - rb)
    if problem.chambers:
        from .geometry import _solid_sdf

        near_ch = np.zeros(len(pts), dtype=bool)
        for ch in problem.chambers:
            near_ch |= _solid_sdf(ch, pts) < 2 * need
        zone &= ~near_ch
    cand = np.nonzero(zone & (sd < need))[0]
    if len(cand):
        best, closed = _cross_section_max(problem, pts[cand], tan[cand])
        width = 2 * best
        bad = (width < spec.diameter + 2 * m) & closed
        if bad.any():
            k = int(np.argmin(np.where(bad, width, np.inf)))
            wk = float(width[k])
            below = "body" if wk < spec.diameter else "body plus twice the margin"
            out.append(f"the channel narrows to {mm(wk):.1f} mm at s = "
                       f"{mm(float(s[cand[k]])):.0f} mm, below the {mm(spec.diameter):.0f} mm "
                       f"{below}"
                       + ("" if below == "body" else f" ({mm(spec.diameter + 2 * m):.1f} mm)"))
    # -- turns tighter than the bend limit allows
    for _s0, _s1, phi, R, i, j in runs:
        mid = (i + j) // 2
        win = slice(max(0, i - 20), min(len(sd), j + 20))
        if len(problem.chambers) and np.any(sd[win] > 0.03):
            continue                           # opens into a chamber: no tube bound
        # slack per side, widened by the chord sagitta L^2 / (8 R) (segments cut inside)
        w = max(0.0, float(np.min(sd[i:j + 1])) - need) + spec.segment_length ** 2 / (8 * R)
        half = min(phi, math.pi) / 2
        R_fit = R - w + (2 * w / (1 - math.cos(half)) if half > 1e-6 else 1e9)
        th = _needed_bend(spec, max(R_fit, 1e-6))
        if th > lim + units.deg_to_rad(0.5):
            out.append(f"the turn at s = {mm(float(s[mid])):.0f} mm (radius "
                       f"{mm(R):.1f} mm, {deg(phi):.0f} deg) needs {deg(th):.1f} deg per joint "
                       f"even on the widest line the channel allows, above the "
                       f"{deg(lim):.0f} deg limit")
    # -- goal
    g = problem.goal
    sdg = float(geometry.signed_distance(problem, g.position[None, :])[0])
    if sdg < need - g.tolerance:
        names = [o.name or o.kind for o in problem.obstacles
                 if _inside_inflated(o, g.position, need)]
        where = f"obstacle '{names[0]}'" if names else "the wall"
        if sdg < 0:
            out.append(f"the goal lies inside {where} ({mm(-sdg):.2f} mm deep)")
        else:
            out.append(f"the goal lies {mm(sdg):.2f} mm from {where}: the tip's body (radius "
                       f"{mm(rb):.1f} mm) plus the {mm(m):.2f} mm margin cannot get within "
                       f"the {mm(g.tolerance):.1f} mm tolerance of it")
    # -- reach
    from .kinematics import joint_gap

    n = spec.segment_count
    reach = n * spec.segment_length + (n - 1) * float(joint_gap(spec, lim))
    # corner cutting saves at most 2 w tan(Phi/2) per turn (w = half the local slack; the
    # largest signed distance near the turn is used, so chambers give generous savings)
    saving = 0.0
    for _s0, _s1, phi, _R, i, j in runs:
        win = slice(max(0, i - 40), min(len(sd), j + 40))
        w = max(0.0, float(np.max(sd[win])) - need)
        saving += 2 * w * math.tan(min(phi, 0.9 * math.pi) / 2)
    lower = max(float(np.linalg.norm(g.position - problem.entry.position)) - g.tolerance,
                problem.route_length - saving - g.tolerance)
    if lower > reach + 1e-9:
        out.append(f"the route is {mm(problem.route_length):.0f} mm long (at least "
                   f"{mm(lower):.0f} mm even cutting corners), longer than the "
                   f"{mm(reach):.0f} mm the {n}-segment robot reaches")
    return out


def _cross_section_max(problem, points, tangents):
    """Largest signed distance (m) in the cross-section through each route point.

    points, tangents : (K, 3).  2D: the normal line; 3D: a polar grid on the normal disc;
    radii up to the largest tube radius + 5 mm at 0.25 mm (2D) / 0.5 mm x 32 angles (3D).
    Returns ``(max (K,) m, closed (K,) bool)``; ``closed`` is True where the sampled
    cross-section ends in material all round (so it is bounded by walls).
    """
    from . import geometry

    rmax = max([float(np.max(ch.radius)) for ch in problem.channels] + [0.01]) + 0.005
    P = np.asarray(points, float)
    T = np.asarray(tangents, float)
    if problem.dim == 2:
        nrm = np.stack([-T[:, 1], T[:, 0], np.zeros(len(T))], axis=1)
        off = np.arange(-rmax, rmax + 1e-9, 0.00025)
        q = P[:, None, :] + off[None, :, None] * nrm[:, None, :]
    else:
        a = np.where(np.abs(T[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        u = np.cross(T, a)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(T, u)
        rad = np.arange(0.0, rmax + 1e-9, 0.0005)
        ang = np.linspace(0.0, 2 * math.pi, 32, endpoint=False)
        cr = (rad[:, None] * np.cos(ang)[None, :]).reshape(-1)
        sr = (rad[:, None] * np.sin(ang)[None, :]).reshape(-1)
        q = P[:, None, :] + cr[None, :, None] * u[:, None, :] + sr[None, :, None] * v[:, None, :]
    sd = geometry.signed_distance(problem, q.reshape(-1, 3)).reshape(q.shape[:2])
    if problem.dim == 2:
        closed = (sd[:, 0] < 0) & (sd[:, -1] < 0)
    else:
        closed = np.all(sd[:, -len(ang):] < 0, axis=1)      # the outermost ring
    return sd.max(axis=1), closed


def _inside_inflated(obstacle, p, d) -> bool:
    from .geometry import _solid_sdf

    try:
        return bool(_solid_sdf(obstacle, np.asarray(p, float)[None, :])[0] < d)
    except Exception:  # noqa: BLE001 - a name for the message only
        return False


# ============================================================================ refinement
def _refine(problem, field_, x0, *, max_iter: int = 20, deadline: float = math.inf):
    """Bounded Levenberg-Marquardt on the bends: tip to the goal, body to the middle.

    x0 : (n,) signed bends (2D) or (n, 2) bend vectors (3D), rad.  Residuals:
    ``(tip - goal) / (0.1 tol)`` and, for every axis sample, ``max(0, c* - c) / 1 mm``
    with ``c`` the field clearance beyond body radius + margin and ``c* =
    CENTRE_CLEARANCE``.  Bends are kept within the limit (clip / radial projection).
    Returns (x, info).
    """
    spec = problem.robot
    lim = problem.bend_limit * (1 - 1e-9)
    goal = problem.goal.position
    tol = problem.goal.tolerance
    need = spec.radius + problem.margin + FIELD_SAFETY
    two_d = problem.dim == 2
    shape = np.shape(x0)
    approach = None
    if problem.goal.approach is not None:
        approach = np.asarray(problem.goal.approach, float)[: (2 if two_d else 3)][None, :]
    x = np.array(x0, dtype=float).reshape(-1)

    def project(v):
        if two_d:
            return np.clip(v, -lim, lim)
        b = v.reshape(-1, 2)
        nrm = np.hypot(b[:, 0], b[:, 1])
        sc = np.where(nrm > lim, lim / np.maximum(nrm, 1e-300), 1.0)
        return (b * sc[:, None]).reshape(-1)

    if two_d:
        from .kinematics import planar_forward_kinematics

        d0 = problem.entry.direction
        h0 = math.atan2(float(d0[1]), float(d0[0]))
        xy0 = problem.entry.position[:2]

    def residuals(X):                     # X (B, dim) -> (B, m)
        if two_d:
            fk = planar_forward_kinematics(spec, X, entry_xy=xy0, entry_heading=h0)
        else:
            th, g = _vec_to_polar(X.reshape(len(X), -1, 2))
            fk = chain_from_bends(problem, th, g)
        tip = (fk.tip - goal[None, :]) / (0.1 * tol)
        c = (field_(_axis_samples(fk.poles, REFINE_SAMPLES)) - need).reshape(len(X), -1)
        deficit = (np.maximum(0.0, CENTRE_CLEARANCE - c) / 1e-3) ** 2
        residuals.cmin = c.min(axis=1)
        parts = [tip[:, : (2 if two_d else 3)], deficit]
        if approach is not None:          # soft: tip direction towards goal.approach
            parts.append((fk.tip_direction[:, : (2 if two_d else 3)] - approach) / APPROACH_SCALE)
        return np.concatenate(parts, axis=1)

    geom = field_.geom

    def exact_cmin(v):
        th_, g_ = _signed_to_polar(v) if two_d else _vec_to_polar(v.reshape(-1, 2))
        fk_ = chain_from_bends(problem, th_, g_)
        return float(geom.signed_distance(_axis_samples(fk_.poles).reshape(-1, 3)).min()) - need

    x = project(x)
    r = residuals(x[None])[0]
    cmin = exact_cmin(x)
    cost = float(r @ r)
    lam = 1e-2
    h = 1e-6
    it = 0
    prev = cost
    nt = 2 if two_d else 3

    def _tip_ok(res):                      # tip residual is in units of 0.1 tol
        return float(np.linalg.norm(res[:nt])) < 4.0
    while it < max_iter:
        it += 1
        if time.perf_counter() > deadline:
            break
        X = x[None, :] + h * np.eye(len(x))
        R = residuals(np.vstack([x[None], X]))
        J = (R[1:] - R[0][None]).T / h                               # (m, p)
        r = R[0]
        g = J.T @ r
        A = J.T @ J
        improved = False
        # active set: bends at the limit whose descent direction points outwards stay put
        # (2D box; in 3D the radial projection handles the disc)
        free = np.ones(len(x), dtype=bool)
        if two_d:
            free = ~((np.abs(x) >= lim * (1 - 1e-7)) & (np.sign(-g) == np.sign(x)))
        else:
            b = x.reshape(-1, 2)
            gb = g.reshape(-1, 2)
            out_ = (np.hypot(b[:, 0], b[:, 1]) >= lim * (1 - 1e-7)) & (
                (b * -gb).sum(axis=1) > 0)
            free = ~np.repeat(out_, 2)
        Af = A[np.ix_(free, free)]
        for _ in range(6):
            step = np.zeros(len(x))
            step[free] = np.linalg.solve(
                Af + lam * (np.diag(np.diag(Af)) + 1e-9 * np.eye(int(free.sum()))), -g[free])
            xn = project(x + step)
            rn = residuals(xn[None])[0]
            cn = float(rn @ rn)
            if cn < cost:
                cm = exact_cmin(xn)
                if cm >= min(0.0, cmin):             # never (further) into the margin
                    x, r, cost, cmin = xn, rn, cn, cm
                    lam = max(lam / 3, 1e-7)
                    improved = True
                    break
            lam *= 4
        if not improved or cost < 1e-12:
            break
        if prev - cost < 1e-2 * prev and _tip_ok(r):
            break
        prev = cost
    return x.reshape(shape), {"iterations": it, "cost": cost}


# ============================================================================ OMPL search (child)
def _route_lookup(problem, ds: float = 0.001):
    """Route resampled at ``ds`` (m): (s (M,), points (M, 3)) for the pursuit guide."""
    s, pts, _ = problem.centreline(ds=ds)
    return s, pts


def _make_stepper(problem, field_, need: float, guide: bool, stats: dict | None = None):
    """The exact one-segment step used by the propagator and by the replay.

    ``step(pos, e3, e1, k, u0, u1)`` places slot ``k`` after the slot whose distal pole is
    ``pos`` (for k = 0: the entry) with axis ``e3`` (and ``e1``, 3D only), all tuples in
    world coordinates (m).  The controls ``u`` in [-1, 1] are a deviation from a
    pure-pursuit bend ``b_ref`` (the bend that points the new segment at the route point
    one segment ahead of the nearest route point), ``b = b_ref + 2 lim u |u|``, clipped to
    the bend limit (``guide=False``: ``b_ref = 0``, i.e. the control *is* the bend).
    Returns ``(distal pole, e3', e1', applied bend)`` with the bend a signed float (2D) or
    the bend vector ``(bx, by)`` in the proximal frame (3D), or None when the new
    segment's capsule is closer than ``need`` to a wall (field value) or k >= n.
    """
    spec = problem.robot
    L = spec.segment_length
    r = spec.cap_radius
    nmax = spec.segment_count
    lim = problem.bend_limit
    two_d = problem.dim == 2
    ts = np.linspace(0.0, 1.0, AXIS_SAMPLES)
    stats = {"exact_checks": 0} if stats is None else stats
    stats.setdefault("exact_checks", 0)
    rs, rp = _route_lookup(problem)
    ds = float(rs[1] - rs[0]) if len(rs) > 1 else 0.001
    win = int(0.04 / ds)
    look = int(round(L / ds))
    pitch = L * 1.02

    def target(pos, k):
        i0 = int(k * pitch / ds)
        a, b = max(0, i0 - win), min(len(rs), i0 + win)
        d = rp[a:b, 0] - pos[0]
        e = rp[a:b, 1] - pos[1]
        f = rp[a:b, 2] - pos[2]
        j = a + int(np.argmin(d * d + e * e + f * f))
        return rp[min(len(rs) - 1, j + look)]

    band = FIELD_BAND_2D if two_d else FIELD_BAND_3D
    geom = field_.geom

    def clear_ok(px, py, pz, ex, ey, ez) -> bool:
        pts = np.empty((AXIS_SAMPLES, 3))
        pts[:, 0] = px + ts * (L * ex)
        pts[:, 1] = py + ts * (L * ey)
        pts[:, 2] = pz + ts * (L * ez)
        v = float(field_(pts).min())
        if v >= need + band:
            return True
        if v < need - band:
            return False
        stats["exact_checks"] += 1
        return bool(geom.signed_distance(pts).min() >= need)

    if two_d:
        def step(pos, e3, e1, k, u0, u1):
            if k >= nmax:
                return None
            x, y = pos[0], pos[1]
            c, s = e3[0], e3[1]
            ref = 0.0
            if guide:
                t = target(pos, k)
                ref = math.atan2(c * (t[1] - y) - s * (t[0] - x), c * (t[0] - x) + s * (t[1] - y))
            th = max(-lim, min(lim, ref + DEVIATION * lim * u0 ** 3))
            ch, sh = math.cos(0.5 * th), math.sin(0.5 * th)
            ct, st = math.cos(th), math.sin(th)
            ex, ey = c * ct - s * st, s * ct + c * st
            if k > 0:
                gap = 4.0 * r * math.sin(0.25 * th) ** 2
                px = x + gap * (c * ch - s * sh)
                py = y + gap * (s * ch + c * sh)
            else:
                px, py = x, y
            if not clear_ok(px, py, 0.0, ex, ey, 0.0):
                return None
            return (px + L * ex, py + L * ey, 0.0), (ex, ey, 0.0), None, th
        return step

    def step(pos, e3, e1, k, u0, u1):
        if k >= nmax:
            return None
        x, y, z = pos
        e2 = (e3[1] * e1[2] - e3[2] * e1[1], e3[2] * e1[0] - e3[0] * e1[2],
              e3[0] * e1[1] - e3[1] * e1[0])
        bx = by = 0.0
        if guide:
            t = target(pos, k)
            d = (t[0] - x, t[1] - y, t[2] - z)
            dx = d[0] * e1[0] + d[1] * e1[1] + d[2] * e1[2]
            dy = d[0] * e2[0] + d[1] * e2[1] + d[2] * e2[2]
            dz = d[0] * e3[0] + d[1] * e3[1] + d[2] * e3[2]
            rho = math.hypot(dx, dy)
            if rho > 1e-12:
                th_ref = math.atan2(rho, dz)
                bx, by = th_ref * dx / rho, th_ref * dy / rho
        bx += DEVIATION * lim * u0 ** 3
        by += DEVIATION * lim * u1 ** 3
        th = math.hypot(bx, by)
        if th > lim:
            bx, by, th = bx * lim / th, by * lim / th, lim
        if th > 1e-15:
            cg, sg = bx / th, by / th
        else:
            cg, sg = 1.0, 0.0
        a = [cg * e1[i] + sg * e2[i] for i in range(3)]        # bend direction (world)
        ct, st = math.cos(th), math.sin(th)
        vt = 1.0 - ct
        n3 = [ct * e3[i] + st * a[i] for i in range(3)]
        # e1' = R e1, R = rotation by th about kax = -sg e1 + cg e2 (Rodrigues)
        kax = [-sg * e1[i] + cg * e2[i] for i in range(3)]
        kx1 = (kax[1] * e1[2] - kax[2] * e1[1], kax[2] * e1[0] - kax[0] * e1[2],
               kax[0] * e1[1] - kax[1] * e1[0])
        n1 = [ct * e1[i] + st * kx1[i] - vt * sg * kax[i] for i in range(3)]
        if k > 0:
            gap = 4.0 * r * math.sin(0.25 * th) ** 2
            h2 = 0.5 * th
            bis = [math.sin(h2) * a[i] + math.cos(h2) * e3[i] for i in range(3)]
            px, py, pz = x + gap * bis[0], y + gap * bis[1], z + gap * bis[2]
        else:
            px, py, pz = x, y, z
        if not clear_ok(px, py, pz, n3[0], n3[1], n3[2]):
            return None
        return ((px + L * n3[0], py + L * n3[1], pz + L * n3[2]), tuple(n3), tuple(n1),
                (bx, by))
    return step


def _replay(problem, step, controls):
    """Re-run the exact steps of an OMPL control path: controls [(u0, u1, steps)] ->
    applied bends, (n,) signed (2D) or (n, 2) bend vectors (3D), rad."""
    e = problem.entry
    pos = tuple(float(v) for v in e.position)
    e3 = tuple(float(v) for v in e.direction)
    e1 = tuple(float(v) for v in e.reference)
    out = []
    k = 0
    for u0, u1, n in controls:
        for _ in range(n):
            res = step(pos, e3, e1, k, u0, u1)
            if res is None:
                raise RuntimeError("replaying the OMPL path hit a wall (propagator mismatch)")
            pos, e3, n1, b = res
            if n1 is not None:
                e1 = n1
            out.append(b)
            k += 1
    return np.array(out, dtype=float)


def _ompl_search(problem, planner: str, seed: int, time_limit: float, refine: bool,
                 seed_ompl: bool, guide: bool = True) -> dict:
    """Run the OMPL search; returns plain data (numpy arrays, floats, strings)."""
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    t_start = time.perf_counter()
    deadline = t_start + time_limit
    t_child = time.perf_counter()
    c_child = time.process_time()
    ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    if seed_ompl:
        ou.RNG.setSeed(int(seed) + 1)          # OMPL treats seed 0 as "use the clock"
    np.random.seed(int(seed) & 0xFFFFFFFF)

    spec = problem.robot
    L = spec.segment_length
    nmax = spec.segment_count
    safety = FIELD_SAFETY if problem.dim == 2 else FIELD_SAFETY_3D
    need = spec.radius + problem.margin + safety
    field_ = ClearanceField(problem)
    two_d = problem.dim == 2
    goal = problem.goal.position
    coarse = max(COARSE_FACTOR * problem.goal.tolerance, COARSE_MIN)
    nan = float("nan")

    lo = np.full(3, -1.0)
    hi = np.full(3, 1.0)
    lo[: field_.dim] = field_.lo
    hi[: field_.dim] = field_.lo + (np.array(field_.shape) - 1) * field_.h
    dim = 5 if two_d else 10
    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    if two_d:
        rng = [(lo[0], hi[0]), (lo[1], hi[1]), (-L, L), (-L, L), (0.0, SLOT_SCALE * (nmax + 1))]
    else:
        rng = [(lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])] + [(-L, L)] * 6 + [
            (0.0, SLOT_SCALE * (nmax + 1))]
    for i, (a, b) in enumerate(rng):
        bounds.setLow(i, float(a))
        bounds.setHigh(i, float(b))
    space.setBounds(bounds)
    pdim = 2 if two_d else 3
    P = np.zeros((pdim, dim))
    P[np.arange(pdim), np.arange(pdim)] = 1.0
    cell = 0.005
    proj = ob.RealVectorLinearProjectionEvaluator(space, [cell] * pdim, np.asfortranarray(P))
    space.registerDefaultProjection(proj)

    cspace = oc.RealVectorControlSpace(space, 1 if two_d else 2)
    cb = ob.RealVectorBounds(1 if two_d else 2)
    cb.setLow(-1.0)
    cb.setHigh(1.0)
    cspace.setBounds(cb)
    si = oc.SpaceInformation(space, cspace)
    counters = {"propagations": 0, "rejected": 0}
    # attempts alternate between the route-guided and the unguided stepper (a guide that
    # pulls back to the route cannot go round an obstacle lying on it)
    steppers = {True: _make_stepper(problem, field_, need, True, counters),
                False: _make_stepper(problem, field_, need, False, counters)}
    mode = {"guide": bool(guide)}

    def step(*a):
        return steppers[mode["guide"]](*a)

    if two_d:
        def propagate(start, u, duration, res):
            counters["propagations"] += 1
            k = int(round(start[4] / SLOT_SCALE))
            out = None
            if start[0] == start[0]:
                out = step((start[0], start[1], 0.0), (start[2] / L, start[3] / L, 0.0),
                           None, k, u[0], 0.0)
            if out is not None:
                (px, py, _), (ex, ey, _), _, _ = out
                res[0], res[1], res[2], res[3] = px, py, L * ex, L * ey
            else:
                counters["rejected"] += 1
                res[0] = nan
                res[1] = res[2] = res[3] = 0.0
            res[4] = SLOT_SCALE * (k + 1)
    else:
        def propagate(start, u, duration, res):
            counters["propagations"] += 1
            k = int(round(start[9] / SLOT_SCALE))
            out = None
            if start[0] == start[0]:
                out = step((start[0], start[1], start[2]),
                           (start[3] / L, start[4] / L, start[5] / L),
                           (start[6] / L, start[7] / L, start[8] / L), k, u[0], u[1])
            if out is not None:
                pos, n3, n1, _ = out
                for i in range(3):
                    res[i] = pos[i]
                    res[3 + i] = L * n3[i]
                    res[6 + i] = L * n1[i]
            else:
                counters["rejected"] += 1
                res[0] = nan
                for i in range(1, 9):
                    res[i] = 0.0
            res[9] = SLOT_SCALE * (k + 1)

    si.setStateValidityChecker(lambda st: bool(st[0] == st[0]))
    si.setStatePropagator(propagate)
    si.setPropagationStepSize(1.0)
    si.setMinMaxControlDuration(1, MAX_CONTROL_STEPS)
    si.setup()

    start = space.allocState()
    e = problem.entry
    start[0], start[1] = float(e.position[0]), float(e.position[1])
    if two_d:
        start[2], start[3] = float(L * e.direction[0]), float(L * e.direction[1])
        start[4] = 0.0
    else:
        start[2] = float(e.position[2])
        for i in range(3):
            start[3 + i] = float(L * e.direction[i])
            start[6 + i] = float(L * e.reference[i])
        start[9] = 0.0

    _, rpts, rtan = problem.route
    end_dir = problem.goal.approach if problem.goal.approach is not None else rtan[-1]
    k_goal = min(nmax, max(1, int(round(problem.route_length / L))))

    class TipGoal(ob.GoalSampleableRegion):
        def __init__(self, si_):
            super().__init__(si_)
            self.setThreshold(coarse)

        def distanceGoal(self, st):
            if two_d:
                return math.hypot(st[0] - goal[0], st[1] - goal[1])
            return math.sqrt((st[0] - goal[0]) ** 2 + (st[1] - goal[1]) ** 2
                             + (st[2] - goal[2]) ** 2)

        def sampleGoal(self, st):
            st[0], st[1] = float(goal[0]), float(goal[1])
            if two_d:
                st[2], st[3] = float(L * end_dir[0]), float(L * end_dir[1])
                st[4] = SLOT_SCALE * k_goal
            else:
                st[2] = float(goal[2])
                for i in range(3):
                    st[3 + i] = float(L * end_dir[i])
                    st[6 + i] = 0.0
                st[9] = SLOT_SCALE * k_goal

        def maxSampleCount(self):
            return 100

    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(start)
    tipgoal = TipGoal(si)
    pdef.setGoal(tipgoal)
    cls = {"RRT": oc.RRT, "KPIECE1": oc.KPIECE1, "EST": oc.EST}[planner]

    def new_planner(si_=si, pdef_=pdef):
        pl_ = cls(si_)
        if planner == "RRT":
            pl_.setGoalBias(GOAL_BIAS)
        pl_.setProblemDefinition(pdef_)
        pl_.setup()
        return pl_

    pl = new_planner()
    candidates = 0
    restarts = 0
    last_violations: list[str] = []
    refine_info: dict = {}
    t_ompl = 0.0
    found = None
    # restarts are counted in propagations, not seconds, so that a seed reproduces the
    # search on a loaded machine too (only the overall time limit depends on the clock)
    attempt_budget = RESTART_PROPAGATIONS_2D if two_d else RESTART_PROPAGATIONS_3D
    attempt_end = attempt_budget

    def done() -> bool:
        return bool(counters["propagations"] >= attempt_end
                    or time.perf_counter() >= deadline)

    ptc = ob.PlannerTerminationCondition(done)
    while True:
        if time.perf_counter() >= deadline:
            break
        if counters["propagations"] >= attempt_end:      # restart with a fresh tree
            del pl
            restarts += 1
            if guide:                  # guided, unguided, guided (x2 budget), unguided, ...
                mode["guide"] = restarts % 2 == 0
                if restarts % 2 == 0:
                    attempt_budget *= 2
            else:
                attempt_budget *= 2
            pl = new_planner()
            attempt_end = counters["propagations"] + attempt_budget
        t0 = time.perf_counter()
        pl.solve(ptc)
        t_ompl += time.perf_counter() - t0
        if not pdef.hasExactSolution():
            continue
        path = pdef.getSolutionPath()
        controls = [(c[0], 0.0 if two_d else c[1], int(round(d)))
                    for c, d in zip(path.getControls(), path.getControlDurations(), strict=True)]
        del path
        pdef.clearSolutionPaths()
        candidates += 1
        x0 = _replay(problem, steppers[mode["guide"]], controls)
        x = x0
        if refine:
            t1 = time.perf_counter()
            x, refine_info = _refine(problem, field_, x0,
                                     deadline=max(deadline, time.perf_counter() + 0.5))
            refine_info["time_s"] = time.perf_counter() - t1
        th, gm = _signed_to_polar(x) if two_d else _vec_to_polar(x)
        viol = verify_path(problem, th, gm)
        if not viol:
            found = (x0, x, th, gm)
            break
        last_violations = viol
    info = {
        "propagations": counters["propagations"],
        "rejected_segments": counters["rejected"],
        "candidates": candidates,
        "restarts": restarts,
        "guided": mode["guide"],
        "field_nodes": field_.evaluated,
        "exact_segment_checks": counters.get("exact_checks", 0),
        "ompl_time_s": t_ompl,
        "refinement": refine_info,
        "violations": last_violations,
        "coarse_goal_m": coarse,
        "search_time_s": time.perf_counter() - t_child,
        "search_cpu_s": time.process_time() - c_child,
    }
    del pl, ptc, new_planner, pdef, tipgoal, si, space, cspace, proj
    if found is None:
        return {"status": "failed", "info": info}
    x0, x, th, gm = found
    return {"status": "exact", "x0": np.asarray(x0), "x": np.asarray(x), "bends": th,
            "directions": gm, "info": info}


def _run_isolated(fn, *args):
    """Run ``fn(*args)`` in a forked child; return its (picklable) result or raise."""
    import gc

    r, w = os.pipe()
    pid = -1
    gc.freeze()              # the child's collector must not touch (copy) the parent's pages
    try:
        pid = os.fork()
    finally:
        if pid != 0:
            gc.unfreeze()
    if pid == 0:                                        # child
        code = 0
        try:
            gc.disable()
            os.close(r)
            try:
                payload = ("ok", fn(*args))
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                payload = ("err", exc)
            data = pickle.dumps(payload)
            with os.fdopen(w, "wb") as fh:
                fh.write(data)
        except BaseException:  # noqa: BLE001
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        data = fh.read()
    _, status = os.waitpid(pid, 0)
    if not data:
        from .errors import SearchFailedError

        how = (f"signal {os.WTERMSIG(status)}" if os.WIFSIGNALED(status)
               else f"exit code {os.WEXITSTATUS(status)}")
        raise SearchFailedError(f"the OMPL search process died without a result ({how}); "
                                "set JSNAKE_DEBUG=1 and rerun with isolate=False to see why.")
    kind, value = pickle.loads(data)
    if kind == "err":
        raise value
    return value


_SEEDED = {"done": False}


# ============================================================================ public entry
def find_path(problem, planner: str = DEFAULT_PLANNER, seed: int = 0,
              time_limit: float = DEFAULT_TIME_LIMIT, *, refine: bool = True,
              isolate: bool | None = None, check: bool = True,
              guide: bool = True) -> SearchResult:
    """Search a verified path for ``problem`` (see the module docstring).

    Parameters
    ----------
    problem : planner.problem.Problem.
    planner : one of :data:`PLANNERS` ("RRT" default, "KPIECE1", "EST"; ompl.control).
    seed : int; seeds OMPL (once, in the search process) and numpy.
    time_limit : s, wall-clock budget for planning + refinement + verification.
    refine : run the tip/centring refinement (without it the OMPL path must already
        reach the goal tolerance, which it rarely does: use for experiments only).
    isolate : run OMPL in a forked child (default True where ``os.fork`` exists), which
        makes ``seed`` reproducible in any process.
    check : run :func:`diagnose` first and raise
        :class:`~planner.errors.InfeasibleProblemError` with its reasons.
    guide : True (default): attempts alternate between the route-guided stepper (controls
        are deviations from a pure-pursuit bend along the route; first) and the unguided
        one; False: unguided only (the control is the bend itself; for the comparisons in
        the module docstring).

    Returns
    -------
    :class:`SearchResult` with status "exact" (verified by :func:`verify_path`) or
    "failed".  Raises ``ValueError`` for an unknown planner name.
    """
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}")
    from ompl import base, control, util  # noqa: F401  (import before timing and forking)

    from . import geometry, kinematics  # noqa: F401

    t0 = time.perf_counter()
    c0 = time.process_time()
    if check:
        reasons = diagnose(problem)
        if reasons:
            raise InfeasibleProblemError(
                f"{problem.file or problem.name}: the problem is infeasible for this robot: "
                + "; ".join(reasons) + ".", reasons=reasons)
    if isolate is None:
        isolate = hasattr(os, "fork")
    t_diag = time.perf_counter() - t0
    budget = max(0.05, time_limit - t_diag)
    if isolate:
        raw = _run_isolated(_ompl_search, problem, planner, int(seed), budget, refine, True,
                            guide)
        seeded = True
    else:
        seeded = not _SEEDED["done"]
        _SEEDED["done"] = True
        raw = _ompl_search(problem, planner, int(seed), budget, refine, seeded, guide)
    info = dict(raw["info"])
    info.update({"diagnose_time_s": t_diag, "seed_applied": seeded, "isolated": bool(isolate)})
    # CPU seconds of this call: the parent's own plus (if forked) the child's search
    info["cpu_s"] = (time.process_time() - c0) + (info.get("search_cpu_s", 0.0) if isolate
                                                   else 0.0)
    if raw["status"] != "exact":
        return SearchResult(status="failed", planner=planner, seed=int(seed),
                            time_s=time.perf_counter() - t0, diagnostics=info)
    th, gm = raw["bends"], raw["directions"]
    fk = chain_from_bends(problem, th, gm)
    clr = geometry.segment_clearance(problem, fk.poles[:, 0], fk.poles[:, 1],
                                     problem.robot.radius)
    signed = raw["x"] if problem.dim == 2 else None
    info["ompl_bends_deg"] = np.round(units.rad_to_deg(np.asarray(raw["x0"])), 4).tolist()
    if problem.goal.approach is not None:      # reported, not enforced by the search
        c = float(np.clip(fk.tip_direction @ problem.goal.approach, -1.0, 1.0))
        info["approach_error_deg"] = float(units.rad_to_deg(math.acos(c)))
    return SearchResult(
        status="exact", bends=th, directions=gm, signed_bends=signed, points=fk.points,
        clearances=clr, min_clearance=float(clr.min()),
        length=_path_length(problem.robot, th),
        tip_error=float(np.linalg.norm(fk.tip - problem.goal.position)),
        planner=planner, seed=int(seed), time_s=time.perf_counter() - t0, diagnostics=info)
