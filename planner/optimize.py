"""Bend angles, cycle partition and FJM order by CasADi NLP (the design card's core).

After the search (``planner.search.find_path``) has found a chain that fits, this
module picks the per-joint bends, the FTL cycle partition (how many slots each
cycle advances) and the FJM extension order (ES1..ES4) that minimise the
predicted wall force of the whole execution, plus a secondary execution-time
term.  Measured choices are in ``bench/plan.md`` (``jsnake bench plan``); the
library facts behind them in ``shared/notes/casadi-nlp.md``.

Formulation
-----------
* **Multiple shooting.**  Per slot ``j`` the bend (2D: a signed angle kappa_j;
  3D: a bend vector ``b_j = theta (cos gamma, sin gamma)``, no twist singularity
  at zero bend) and the state of segment ``j`` (its distal pole and heading in
  2D, distal pole and 3x3 frame in 3D) are decision variables, linked by one SX
  step function ``.map``-ed inside an MX graph.  The Hessian stays banded, so
  the solve time grows near-linearly with the number of slots.
* **Kinematics** exactly as :func:`planner.kinematics.forward_kinematics`
  (rolling caps, docs/conventions.md): slot 0's proximal pole is the entry, and
  ``p_{k+1} = d_k + F_k offset(b_{k+1})``, ``F_{k+1} = F_k J(b_{k+1})``,
  ``d_{k+1} = p_{k+1} + L F_{k+1} e3`` with K's CasADi blocks (Taylor series
  near zero bend, so no NaN Jacobian at the straight start).
* **Clearance.**  Three points per segment (at 1/3, 2/3 and the distal pole) must lie
  in the free space shrunk by body radius + margin.  Each point has a fixed
  *region* (the nearest tube sample's tangent line or, past a tube end, its end
  sphere; a chamber; every obstacle's nearest face/side), written as a generic
  quadric ``g = al |(p-a) - ((p-a).t) t|^2 + w.(p-a)`` whose data are NLP
  *parameters*: re-assigning the regions between solves (as the notes
  recommend) never rebuilds the solver.  Lengths inside the NLP are in mm (a
  scaling only; the API is SI).
* **One tendon command per cycle**: the joints steered in one cycle get equal
  bends, through constraints ``b_{j+1} - b_j = 0`` between slots of the same
  cycle (free otherwise).  A partition only changes constraint bounds, so one
  built solver serves every candidate partition.
* **Objective**: the mechanics model's predicted wall force over the execution, i.e.
  ``planner.mechanics.simulate``'s prediction of the plan itself (its cycles, tendon
  commands and FJM order): per stage (deployed length) the simulated peak contact
  force and the time-weighted mean (:class:`SimulatedForceModel`; the peak enters
  through an epigraph variable), a friction cost on bends above the gentle 10 deg when
  sharp bends are allowed, and the execution time (fewer cycles = fewer jam switches),
  constant for a partition, in the discrete choice.  The simulation is numpy code (a
  CasADi callback would be 10-20x slower and still non-smooth), so the NLP carries its
  first-order model about the current bends (forward differences along one direction
  per cycle, 0.5 deg) with a proximal term and a trust region on every bend, and
  :meth:`ChainNLP.solve` re-linearises at each accepted step; a step is accepted only
  if the *simulated* merit decreases.  The geometry stays exact CasADi.  Measured
  (``jsnake bench plan``, bench/plan.md "Force-model agreement": the linearisation
  against the simulation at 0.5 / 1 / 3 deg steps): small steps are predicted well
  where the simulated peak is smooth, and a larger step can press the body into a ring
  so that the simulated force jumps (the trust region rejects such steps).  The CasADi
  force core (:class:`MechanicsForceModel`, ``--force-model core``: one equilibrium per
  stage with every FJM jammed at the planned bends) predicts the simulated peak poorly
  and ranks the partitions weakly (same table: core / sim ratio and Spearman), because
  the simulated force is carried by states it does not model (advance sub-steps along
  the interpolated rails, the steer's under-bend, the extension friction).  Cost: per
  linearisation one partial run per cycle (the base run is the last accepted step's);
  the number of simulations per optimisation is in bench/plan.md, "Solve times".
  3D problems (the mechanics model is planar) use :class:`ClearanceForceModel`,
  a smooth wall-proximity stand-in, and say so in the plan.
* **Discrete choices**: candidate partitions from a segmented-least-squares DP over
  the designed bends at several cycle prices (plus one slot per cycle), then a
  first-improvement local search (merge / split / shift one slot between
  neighbouring cycles; ``local_rounds``), each screened by a warm-started NLP (the
  feasible bends of that partition nearest the warm start: the force model is zero
  there) and scored by its simulation; the best one is refined
  (``SimulatedForceModel.refine_top``).  Two starts are explored this way, the search
  path and the designed centre line (when it is a valid plan), and the better result
  is kept: the simulated force is rugged (a 1-3 deg step can raise it 25x), so the
  local optimum depends on the start (s_sharp, mechanics model before M3: 320 mN
  from the search path, 194 mN from the centre line).  Finite differences
  re-simulate only the cycles from the perturbed one on
  (:class:`CheckpointedSimulation`).
  ``partitions="exhaustive"`` enumerates every composition.  Measured on S-sharp
  under the CasADi core (session 1, ``bench/plan.md`` history): the DP alone (3
  candidates) is far from the exhaustive optimum (1490 candidates); the local
  search closes part of the gap at ~20 more solves.  The refinement keeps the FJM
  order fixed (ES1, its sensitivities would cost 4x the simulations), so
  :func:`choose_by_simulation` decides between the refined candidates (and the naive
  plan) and among ES1..ES4 with the full simulation
  (``planner.mechanics.simulate``): exact enumeration of 4 orders, cheaper and
  simpler than a mixed-integer solve (the notes measured bonmin's B-BB slower than
  enumerating the 4 NLPs, its other algorithms infeasible on this nonconvex class).
  **Sampled competitors** (2D, off by default: :data:`EXPLORE_SAMPLES` says why):
  seeded random feasible plans (:func:`explore_candidates`, :mod:`planner.sampling`)
  can compete in the same choice, for a model whose simulated peak has low basins
  beyond the trust region's reach (``jsnake bench plan-study`` measures it).
* A failed solve raises :class:`~planner.errors.SolveFailedError` carrying the
  solver status, the violated constraints and the last iterate; there is no
  silent fallback.
* **Independent check.**  Every plan this module returns passed :func:`verify_plan`
  (numpy FK + ``planner.geometry``): the best solved candidate that passes it is the
  result (``solver["verification"]`` lists the rejected ones with their violations);
  when none passes, the status is "verification_failed" (or SolveFailedError) and the
  result carries no cycles.  :func:`choose_by_simulation` checks its competitors the
  same way.  :func:`search_path_result` turns the verified search path into a plan
  for callers that choose that alternative explicitly (``jsnake plan
  --on-optimize-failure search-path``, reported in the plan).
* **Cost.**  :func:`predict` memoises simulations on their exact inputs (the FJM
  order is ignored in tendon-only mode); :class:`SimPool` can run the independent
  simulations of the discrete choices in forked workers (off by default: no gain
  measured on the 2-core machine); the force core's true values are memoised per
  bend vector, and a start's true merit is evaluated only when the trust-region test
  needs it.  A refinement ends when a rejected step halves the trust radius below
  ``SimulatedForceModel.min_trust`` (fd_step / 4; measured on the 5 paper channels:
  the same plans and peaks, 0-10 fewer full simulations per ``jsnake plan``); the
  finite-difference resumes of one linearisation can be dealt to forked workers
  (``SimulatedForceModel.fd_workers``, off by default: no gain measured on the shared
  2-core machine).  The simulation of an accepted trust-region step keeps its per-cycle
  checkpoints, so the linearisation about it needs no base run of its own (s_sharp: 2
  base runs instead of 8).  IPOPT's cold solves use the adaptive barrier update and a
  re-solve after a region re-assignment starts from the previous multipliers
  (``ChainNLP.dual_resolve``).
* **Effort.**  ``effort="fast"`` (:data:`EFFORTS`, ``jsnake plan --effort fast``) is an
  explicit budget that trades force for time: one warm start, a capped local search,
  one refinement step; the default "full" is the search that gave the best plans
  (``bench/plan.md``, "Effort", both measured).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import kinematics as kin
from .errors import BadInputError, SolveFailedError
from .schedule import Cycle, estimate_duration
from .settings import env_int

#: FJM extension strategies (paper Sec. V-B): ESk = FJM k first, the rest in
#: increasing index order (the paper's "CW order"; its numbering is not given).
STRATEGIES: tuple[str, ...] = ("ES1", "ES2", "ES3", "ES4")

#: Clearance sample points along each slot (fractions of the pole-to-pole length).
#: The proximal pole is left out: it lies within the rolling-cap gap (<= 0.8 mm)
#: of the previous slot's distal pole, and the two nearly identical constraints
#: made IPOPT cycle (measured: 1000 iterations vs 16 on S-sharp).  With 5 mm
#: between samples a straight segment in a tube of centreline radius >= 57 mm
#: deviates from its sampled clearance by <= 5^2/(8 * 57) = 0.055 mm, covered by
#: ``clearance_slack`` (0.1 mm); the independent check afterwards is exact.
SAMPLE_T: tuple[float, ...] = (1.0 / 3.0, 2.0 / 3.0, 1.0)
#: The NLP puts the tip within this fraction of the goal tolerance.
TIP_FRACTION = 0.8
#: NLP length unit, m (positions inside the NLP are in mm).
_S = 1e-3
_INF = float("inf")


def strategy_order(strategy: str, fjm_count: int = 4) -> tuple[int, ...]:
    """FJM order of strategy ``ESk``: ``(k, k+1, ...)`` wrapping, 1-based FJM indices."""
    s = str(strategy).upper()
    k = int(s[2:]) if s.startswith("ES") and s[2:].isdigit() else 0
    if not 1 <= k <= fjm_count:
        raise BadInputError(f"unknown extension strategy {strategy!r}: use ES1..ES{fjm_count}.")
    return tuple((k - 1 + i) % fjm_count + 1 for i in range(fjm_count))


# =========================================================================== options / results
@dataclass(frozen=True)
class Weights:
    """Objective weights (forces in mN, time in s).

    peak, mean : weight of the peak and of the mean predicted wall force (per mN).
    time : weight of the execution time (per s): secondary, about 2 mN per
        saved 20 s cycle by default.
    friction : weight of the friction cost above the gentle bend (per rad^2 of
        theta^2 excess, scaled by 1/theta_gentle^2), sharp mode only.
    approach : weight of (1 - cos) of the tip axis against the goal's approach
        direction, when the goal has one.
    """

    peak: float = 1.0
    mean: float = 0.5
    time: float = 0.1
    friction: float = 1.0
    approach: float = 10.0


@dataclass
class SolveRecord:
    """One NLP solve (one partition, one strategy): status, timings, iterate."""

    partition: tuple[int, ...]
    strategy: str
    success: bool
    status: str
    iterations: int
    solve_time_s: float
    objective: float
    force_peak_mN: float
    force_mean_mN: float
    duration_s: float
    total: float
    x: np.ndarray
    reassignments: int = 0
    violations: list = field(default_factory=list)
    outer: int = 1
    #: sequential models: (model merit, simulated/true merit, max bend step rad) of every
    #: trial step of the trust-region loop (the model's agreement along the iterates)
    trials: list = field(default_factory=list)

    def summary(self) -> dict:
        return {"partition": list(self.partition), "strategy": self.strategy,
                "success": self.success, "status": self.status, "iterations": self.iterations,
                "solve_time_s": self.solve_time_s, "objective": self.objective,
                "force_peak_mN": self.force_peak_mN, "force_mean_mN": self.force_mean_mN,
                "duration_s": self.duration_s, "total": self.total, "outer": self.outer,
                "trials": [[float(a), float(b), float(c)] for a, b, c in self.trials]}


@dataclass
class OptimizeResult:
    """Result of :func:`optimize`.

    status : "optimal" (or "failed" when ``raise_on_failure=False``).
    bends : (n,) rad joint bend magnitudes; directions : (n,) rad bend directions
        (docs/conventions.md); signed_bends : (n,) rad in 2D, else None;
        bend_vectors : (n, 2) rad.
    points : (n+1, 3) m on-axis joint points (kinematics.forward_kinematics).
    cycles : list of :class:`~planner.schedule.Cycle`.
    partition : tuple of slots per cycle.  strategy : "ES1".."ES4" (or "tdcr").
    mode : "fjm" | "tdcr".
    predicted : the mechanics model's ``Prediction`` of the chosen plan (or None if
        ``simulate=False``).
    objective : dict (force_peak_mN, force_mean_mN, duration_s, total).
    solver : dict (name, status, iterations, build_time_s, solve_time_s of the
        chosen solve, total_time_s, n_solves, candidates [SolveRecord.summary()]).
    diagnostics : dict (min_clearance_m, tip_error_m, max_bend_rad, notes).
    """

    status: str
    bends: np.ndarray
    directions: np.ndarray
    signed_bends: np.ndarray | None
    bend_vectors: np.ndarray
    points: np.ndarray
    cycles: list
    partition: tuple
    strategy: str
    mode: str
    predicted: object
    objective: dict
    solver: dict
    diagnostics: dict
    #: other refined candidates [(partition, nlp bends)], for :func:`choose_by_simulation`
    alternatives: list = field(default_factory=list, repr=False)


# =========================================================================== kinematics (CasADi)
def _step_functions(dim: int, r: float, L: float):
    """SX functions of the chain in NLP units (mm, rad).

    Returns ``(step0, step)``.  ``step0(u)`` -> (state of slot 0, samples (3x3));
    ``step(x_prev, u)`` -> (state, samples).  2D state (dx, dy, h): distal pole and
    heading; 3D state (d (3), F column-major (9)).  Samples are the proximal pole,
    the middle and the distal pole (columns, 3D points, z = 0 in 2D).
    """
    if dim == 2:
        u = ca.SX.sym("u", 1)
        xp = ca.SX.sym("xp", 3)
        h0 = ca.SX.sym("h0")
        p0 = ca.SX.sym("p0", 2)

        def e(a):
            return ca.vertcat(ca.cos(a), ca.sin(a))

        def slot(p, h):
            d = p + L * e(h)
            samples = ca.horzcat(*[ca.vertcat(p + (t * L) * e(h), 0) for t in SAMPLE_T])
            return ca.vertcat(d, h), samples

        x0, s0 = slot(p0, h0 + u)
        step0 = ca.Function("step0", [p0, h0, u], [x0, s0])
        hprev = xp[2]
        gap = 4.0 * r * ca.sin(0.25 * u) ** 2
        p = xp[0:2] + gap * e(hprev + 0.5 * u)
        x1, s1 = slot(p, hprev + u)
        return step0, ca.Function("step", [xp, u], [x1, s1])
    u = ca.SX.sym("u", 2)
    xp = ca.SX.sym("xp", 12)
    F0 = ca.SX.sym("F0", 3, 3)
    p0 = ca.SX.sym("p0", 3)

    def slot(p, F):
        d = p + L * F[:, 2]
        samples = ca.horzcat(*[p + (t * L) * F[:, 2] for t in SAMPLE_T])
        return ca.vertcat(d, ca.reshape(F, 9, 1)), samples

    x0, s0 = slot(p0, F0 @ kin.casadi_joint_rotation(u[0], u[1]))
    step0 = ca.Function("step0", [p0, F0, u], [x0, s0])
    Fp = ca.reshape(xp[3:12], 3, 3)
    p = xp[0:3] + Fp @ kin.casadi_joint_offset(u[0], u[1], r)
    x1, s1 = slot(p, Fp @ kin.casadi_joint_rotation(u[0], u[1]))
    return step0, ca.Function("step", [xp, u], [x1, s1])


def _entry_args(problem):
    """Numeric first arguments of ``step0`` (NLP units)."""
    e = problem.entry
    pos = np.asarray(e.position, float) / _S
    d = np.asarray(e.direction, float)
    if problem.dim == 2:
        return [ca.DM(pos[:2]), float(math.atan2(d[1], d[0]))]
    R = np.column_stack([e.reference, np.cross(d, e.reference), d])
    return [ca.DM(pos), ca.DM(R)]


# =========================================================================== regions
class _Regions:
    """Free-space regions of a problem for the NLP's fixed-assignment constraints.

    Each sample point gets ``C`` constraint slots ``g = al |(p-a) - ((p-a).t)t|^2 +
    w.(p-a)`` with bounds: slots ``0 .. c_int-1`` describe the interior region the
    point is assigned to (the nearest tube sample's tangent line, or past a tube
    end its end sphere; a sphere/cylinder/capsule chamber exactly, a box chamber by
    its six planes, any other chamber by its signed distance linearised at the
    point), the rest one per obstacle: the obstacle's signed distance linearised
    at the point (``sd0 + n.(p - p0) >= clearance``, ``n`` its gradient), which is
    conservative for convex obstacles and re-linearised between solves.  Numpy,
    SI in, NLP units (mm) out.  Rows 10-12 of the parameters (bound, sign, scale)
    let a force model form the clearance ``sign * (bound - g) * scale`` (mm).
    """

    PARAM_ROWS = 13  # a (3), t (3), al, w (3), bound, sign (+1 interior, -1 exterior), scale

    def __init__(self, problem, clearance: float, near_points=None, near: float = 0.03):
        self.problem = problem
        self.clr = float(clearance)  # body radius + margin + slack, m
        tubes = []
        for ch in problem.channels:
            rad = np.array(ch.radius, dtype=float)
            for cp in getattr(problem, "checkpoints", ()):
                # a ring narrower than the tube narrows the free space around it
                if cp.inner_radius < rad.max() and np.isfinite(cp.s):
                    near = np.abs(np.asarray(ch.s) - cp.s) <= 0.5 * cp.thickness + 0.002
                    rad[near] = np.minimum(rad[near], cp.inner_radius)
            tubes.append((np.asarray(ch.points, float), np.asarray(ch.tangents, float), rad))
        self.tubes = tubes
        self.chambers = list(problem.chambers)
        self.obstacles = list(problem.obstacles)
        self.skipped = []
        if near_points is not None and len(self.obstacles):
            # obstacles farther than ``near`` beyond the clearance from every point of
            # the start chain get no constraint slot (the final check still sees them)
            P = np.asarray(near_points, float)
            keep = []
            for o in self.obstacles:
                if float(np.min(self.solid_sdf(o, P))) < self.clr + near:
                    keep.append(o)
                else:
                    self.skipped.append(o.name)
            self.obstacles = keep
        kinds = {c.kind for c in self.chambers}
        self.c_int = 6 if "box" in kinds else 3 if "cylinder" in kinds else 1
        self.C = self.c_int + len(self.obstacles)

    # ---- signed distances (numpy, SI)
    @staticmethod
    def solid_sdf(s, P):
        """Signed distance of P (N, 3) m to solid ``s`` (> 0 outside), via planner.geometry."""
        from . import geometry
        return np.asarray(geometry._solid_sdf(s, np.asarray(P, float)), float)

    def _grad(self, s, P, h=1e-6):
        g = np.zeros_like(P)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            g[:, k] = (self.solid_sdf(s, P + e) - self.solid_sdf(s, P - e)) / (2 * h)
        nrm = np.linalg.norm(g, axis=1, keepdims=True)
        return g / np.maximum(nrm, 1e-12)

    def _tube_candidates(self, P):
        """Per tube: (sd (N,), a (N,3), t (N,3), rho (N,)) for points P (N, 3) m."""
        out = []
        for pts, tan, rad in self.tubes:
            d2 = ((P[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
            i = np.argmin(d2, axis=1)
            a, t, rho = pts[i], tan[i], rad[i]
            v = P - a
            proj = (v * t).sum(1)
            end = ((i == 0) & (proj < 0)) | ((i == len(pts) - 1) & (proj > 0))
            lat = v - proj[:, None] * t
            dist = np.where(end, np.linalg.norm(v, axis=1), np.linalg.norm(lat, axis=1))
            tt = np.where(end[:, None], 0.0, t)
            out.append((rho - dist, a, tt, rho))
        return out

    def assign(self, P):
        """Region constraint data for sample points P (N, 3) m.

        Returns ``(params (13, N*C), lb (N*C,), ub (N*C,), key)`` in NLP units; the
        column of sample i, slot c is ``c*N + i``.  ``key`` identifies the
        assignment (to detect when a re-assignment changed nothing).
        """
        P = np.asarray(P, float)
        N = P.shape[0]
        C = self.C
        prm = np.zeros((self.PARAM_ROWS, C, N))
        lb = np.full((C, N), -_INF)
        ub = np.full((C, N), _INF)
        clr = self.clr
        best = np.full(N, -_INF)
        choice = np.full(N, -1)
        tube = self._tube_candidates(P)
        for k, (sd, *_rest) in enumerate(tube):
            better = sd > best
            best[better] = sd[better]
            choice[better] = k
        ch_sd = [-self.solid_sdf(s, P) for s in self.chambers]
        for k, sd in enumerate(ch_sd):
            better = sd > best
            best[better] = sd[better]
            choice[better] = len(tube) + k
        key = [choice.copy()]
        for c in np.unique(choice):
            rows = np.flatnonzero(choice == c)
            if c < len(tube):
                _, a, t, rho = tube[c]
                key.append(np.round(a[rows] / 1e-4))
                self._quad(prm, ub, 0, rows, a[rows], t[rows], rho[rows] - clr, +1)
                continue
            s = self.chambers[c - len(tube)]
            if s.kind == "sphere":
                self._quad(prm, ub, 0, rows, s.center, np.zeros(3), s.radius - clr, +1)
            elif s.kind == "cylinder":
                z = s.rotation[:, 2]
                self._quad(prm, ub, 0, rows, s.center, z, s.radius - clr, +1)
                self._lin(prm, ub, 1, rows, s.center, z, s.half_length - clr, +1)
                self._lin(prm, ub, 2, rows, s.center, -z, s.half_length - clr, +1)
            elif s.kind == "box":
                for ax in range(3):
                    for sg, slot in ((1.0, 2 * ax), (-1.0, 2 * ax + 1)):
                        self._lin(prm, ub, slot, rows, s.center, sg * s.rotation[:, ax],
                                  s.half_extents[ax] - clr, +1)
            else:  # capsule, prism, mesh chambers: linearised interior distance
                n = -self._grad(s, P[rows])
                sd0 = ch_sd[c - len(tube)][rows]
                # sd(p) ~ sd0 - n_out.(p - p0) >= clr  <=>  n_out.(p - p0) <= sd0 - clr
                self._lin(prm, ub, 0, rows, P[rows], n, sd0 - clr, +1)
                key.append(np.round(P[rows] / 1e-4))
        for k, o in enumerate(self.obstacles):
            slot = self.c_int + k
            rows = np.arange(N)
            sd0 = self.solid_sdf(o, P)
            n = self._grad(o, P)
            # sd(p) ~ sd0 + n.(p - p0) >= clr
            a = P
            prm[0:3, slot, rows] = (a / _S).T
            prm[7:10, slot, rows] = n.T
            lo = (clr - sd0) / _S
            lb[slot, rows] = lo
            prm[10, slot, rows] = lo
            prm[11, slot, rows] = -1.0
            prm[12, slot, rows] = 1.0
            key.append(np.round(np.concatenate([n, sd0[:, None]], 1) / 1e-3))
        return (prm.reshape(self.PARAM_ROWS, C * N), lb.reshape(-1), ub.reshape(-1),
                _Key(key))

    @staticmethod
    def _quad(prm, ub, slot, rows, a, t, rmax, sign):
        """Interior squared form ``|lat|^2 <= rmax^2`` (rmax m; < 0 is infeasible)."""
        rmax = np.broadcast_to(np.asarray(rmax, float), rows.shape)
        prm[0:3, slot, rows] = (np.broadcast_to(a, (rows.size, 3)) / _S).T
        prm[3:6, slot, rows] = np.broadcast_to(t, (rows.size, 3)).T
        prm[6, slot, rows] = 1.0
        b = np.where(rmax >= 0, (rmax / _S) ** 2, -1.0)
        ub[slot, rows] = b
        prm[10, slot, rows] = b
        prm[11, slot, rows] = sign
        prm[12, slot, rows] = 1.0 / (2.0 * np.maximum(np.abs(rmax) / _S, 1e-3))

    @staticmethod
    def _lin(prm, ub, slot, rows, a, w, bmax, sign):
        """Interior linear form ``w.(p - a) <= bmax`` (m)."""
        bmax = np.broadcast_to(np.asarray(bmax, float), rows.shape)
        prm[0:3, slot, rows] = (np.broadcast_to(a, (rows.size, 3)) / _S).T
        prm[7:10, slot, rows] = np.broadcast_to(w, (rows.size, 3)).T
        ub[slot, rows] = bmax / _S
        prm[10, slot, rows] = bmax / _S
        prm[11, slot, rows] = sign
        prm[12, slot, rows] = 1.0

    def signed_distance(self, P):
        """Numpy signed distance of P (N, 3) m to the free space (> 0 inside), m."""
        best = np.full(P.shape[0], -_INF)
        for sd, *_ in self._tube_candidates(P):
            best = np.maximum(best, sd)
        for s in self.chambers:
            best = np.maximum(best, -self.solid_sdf(s, P))
        for o in self.obstacles:
            best = np.minimum(best, self.solid_sdf(o, P))
        return best


class _Key:
    """Comparable assignment key (list of arrays)."""

    def __init__(self, parts):
        self.parts = parts

    def __eq__(self, other):
        return (isinstance(other, _Key) and len(self.parts) == len(other.parts)
                and all(np.shape(a) == np.shape(b) and np.array_equal(a, b)
                        for a, b in zip(self.parts, other.parts, strict=True)))

    __hash__ = None


# =========================================================================== force models
@dataclass
class NLPContext:
    """Symbols a :class:`ForceModel` may use to build its CasADi force terms.

    B : (d, n) MX bends (2D signed kappa; 3D bend vectors), rad.
    X : (nx, n) MX segment states (NLP units: mm).
    samples : (3, S n) MX sample points (:data:`SAMPLE_T` along each slot), mm.
    region_g : (3n*C,) MX region constraint values; region_ub : their upper bounds
        as a parameter (mm^2 or mm), so ``clearance`` can be formed.
    problem, dim, n, C.
    """

    B: object
    X: object
    samples: object
    region_g: object
    problem: object
    dim: int
    n: int
    C: int
    region_params: object = None


class ForceModel:
    """Pluggable objective: CasADi-built predicted wall forces (mN) of an execution.

    ``build(ctx)`` returns a dict: ``forces`` (K,1) MX in mN (their peak enters
    through an epigraph variable), optionally ``mean`` (MX scalar, mN; default the
    mean of ``forces``) and ``param`` (an MX symbol whose numeric value
    ``values(bends, partition, strategy)`` supplies per solve, so one solver serves
    every candidate).  ``sequential`` models are *local* models of an expensive
    force (a linearisation about ``bends``): :meth:`ChainNLP.solve` then runs a
    trust-region loop that re-linearises at each accepted step and measures the
    true force with ``true_forces(bends) -> (forces (K,), mean)``.
    """

    name = "abstract"
    sequential = False
    expandable = True
    #: whether the force terms depend on the FJM order (else the order is chosen by
    #: the full simulation, :func:`choose_strategy`)
    depends_on_strategy = False

    def build(self, ctx: NLPContext) -> dict:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget per-run state (caches, assignments): :func:`optimize` calls it first,
        so a run in a long process gives what a fresh process gives."""

    def values(self, bends, partition, strategy: str) -> np.ndarray:
        return np.zeros(0)

    def set_context(self, partition, strategy: str) -> None:
        """The partition and FJM order the next ``true_forces`` calls refer to
        (:meth:`ChainNLP.solve` sets it; models whose force ignores them do nothing)."""

    def screening_values(self, bends, partition, strategy: str) -> np.ndarray:
        """Parameter values shared by the screening solves of many partitions."""
        return self.values(bends, partition, strategy)

    def true_forces(self, bends):
        raise NotImplementedError


class MechanicsForceModel(ForceModel):
    """The mechanics model's predicted wall force (``planner.mechanics.casadi_force_terms``,
    planar): per stage (deployed length) the smooth peak contact force of the chain
    jammed at the planned bends, and the mean contact force, in N.

    Its CasADi graph embeds one Newton rootfinder per stage (implicit-function
    derivatives).  An exact Hessian through it costs ~90 ms per evaluation for 12
    slots (measured), so instead of handing it to IPOPT the NLP carries its
    first-order model about the current bends, ``f0 + J (b - b0)`` (parameters),
    inside a trust region, and :meth:`ChainNLP.solve` re-linearises (sequential
    linear programming on the force, exact on the geometry).
    """

    name = "mechanics"
    sequential = True
    #: the NLP holds only the linear model (parameters), not the rootfinder graph, so it
    #: expands to SX: measured 2x faster IPOPT solves (s_sharp 0.44 -> 0.20 s for the 15
    #: solves of one optimize(), same bends to 1e-4 deg)
    expandable = True

    def __init__(self, problem, mode: str = "fjm", n: int | None = None):
        from . import mechanics
        n = int(n if n is not None else len(problem.reference_bends()))
        b = ca.MX.sym("b", n)
        t0 = time.perf_counter()
        ft = mechanics.casadi_force_terms(problem, b, mode=mode)
        self.ft = ft
        sp = ft.stage_peak
        self.K = int(sp.shape[0])
        self.n = n
        # one Jacobian of the stacked values (stage peaks and mean) on the expression
        # graph: measured in fresh processes (c_gentle) 0.125 s to build and 9.5 ms per
        # evaluation, vs 0.167 s / 11.4 ms for separate jacobian + gradient and 0.25 s /
        # 15 ms for forward-mode AD with n seeds
        v = ca.vertcat(sp, ft.mean)
        self._jac = ca.Function("mech", [b, ft.parameters], [v, ca.jacobian(v, b)])
        self._val = ca.Function("mech_val", [b, ft.parameters], [sp, ft.mean])
        self._assigned_at = None
        self._tf_cache: dict = {}
        self.build_time_s = time.perf_counter() - t0

    def reset(self) -> None:
        self._assigned_at = None
        self._tf_cache.clear()
        self.mu = type(self).mu

    def _assign(self, bends):
        b = np.asarray(bends, float).ravel()
        if self._assigned_at is None or np.max(np.abs(b - self._assigned_at)) > 1e-3:
            self.ft.assign(b)
            self._assigned_at = b.copy()
        return self.ft.parameter_values

    def build(self, ctx):
        n, K = ctx.n, self.K
        P = ca.MX.sym("mech_lin", K + K * n + 1 + n + n + 1)
        f0 = P[0:K]
        Jm = ca.reshape(P[K:K + K * n], K, n)
        m0 = P[K + K * n]
        gm = P[K + K * n + 1:K + K * n + 1 + n]
        b0 = P[K + K * n + 1 + n:K + K * n + 1 + 2 * n]
        mu = P[-1]
        d = ca.reshape(ctx.B, -1, 1) - b0
        # proximal term (mN/rad^2, adapted by the trust-region loop): the force is far
        # from linear at the scale of a degree (contacts switch on and off)
        return {"forces": 1e3 * (f0 + Jm @ d), "mean": 1e3 * (m0 + ca.dot(gm, d)), "param": P,
                "prox": 0.5 * mu * ca.sumsqr(d)}

    def values(self, bends, partition, strategy):
        b = np.asarray(bends, float).ravel()
        pv = self._assign(b)
        v, Jv = (np.asarray(x) for x in self._jac(b, pv))
        K = self.K
        sp, m = v.ravel()[:K], v.ravel()[K:K + 1]
        J, g = Jv[:K, :], Jv[K, :]
        return np.concatenate([sp, J.reshape(-1, order="F"), m, g.ravel(), b, [self.mu]])

    #: proximal weight of the linearised model, mN/rad^2 (set by ChainNLP.solve)
    mu = 1e4

    def true_forces(self, bends):
        """(stage peaks (K,) mN, mean mN) of the true force core at ``bends`` (memoised
        on the exact bends: the trust-region loop asks for the same point repeatedly)."""
        b = np.asarray(bends, float).ravel()
        key = b.tobytes()
        hit = self._tf_cache.get(key)
        if hit is not None:
            return hit[0].copy(), hit[1]
        sp, m = self._val(b, self._assign(b))
        out = (1e3 * np.asarray(sp).ravel(), 1e3 * float(np.asarray(m).ravel()[0]))
        if len(self._tf_cache) >= 256:
            self._tf_cache.pop(next(iter(self._tf_cache)))
        self._tf_cache[key] = out
        return out[0].copy(), out[1]


def _stage_summary(records, K: int):
    """(stage peaks (K,) mN, time-weighted mean wall force mN) of simulation records, as
    ``planner.mechanics.simulate`` aggregates them (stage m: ``ell`` in (m-1, m])."""
    sp = np.zeros(K)
    for r in records:
        m = min(max(int(math.ceil(r.ell - 1e-9)) - 1, 0), K - 1)
        sp[m] = max(sp[m], r.peak_force)
    mean = float(np.average([r.wall_force for r in records],
                            weights=[max(r.duration, 1e-6) for r in records]))
    return 1e3 * sp, 1e3 * mean


class CheckpointedSimulation:
    """Re-simulate a plan from the start of cycle c (finite differences of the simulation).

    The states before cycle c do not depend on cycle c's bends, so a perturbation of
    cycle c only needs cycles c.. again.  :meth:`base` runs the simulator
    (:class:`planner.mechanics.ftl.FtlSimulator`, set up as ``planner.mechanics.simulate``
    sets it up) and keeps a copy of it at the start of every cycle (taken when ``run``
    sets ``cycle_index``); :meth:`resume` continues a copy with other cycles.  The copies
    share the model, environment, spec and parameters (read-only;
    ``FtlSimulator.__deepcopy__``).  The result must equal
    ``simulate``'s: :class:`SimulatedForceModel` checks the base run against it and stops
    using checkpoints if they ever differ (``stats["checkpoint_mismatch"]``).
    """

    def __init__(self, problem, mode: str, params=None):
        from .mechanics import Env, load_params
        self.problem = problem
        self.mode = mode
        self.params = params or load_params()
        self.env = Env.from_problem(problem)
        self.spec = problem.robot
        self.snaps: list = []
        self.records: list = []

    def _sim(self, signed, cycles):
        sim = _snapshotting_class()(self.spec, self.env, np.asarray(signed, float), cycles,
                                    self.mode, self.params, record_rects=False)
        if getattr(self.problem, "paper", None):
            sim.tube_extra = self.params.paper_rig_clearance
        return sim

    def recorder(self):
        """A ``simulator`` factory for ``planner.mechanics.simulate`` (through
        :func:`predict`): the full simulation it builds keeps its checkpoints here, so
        the finite differences about a point the trust-region loop simulated anyway
        (an accepted step) need no base run of their own; :meth:`adopt` takes them."""
        def make(spec, env, signed, cycles, mode, params, record_rects=True):
            sim = _snapshotting_class()(spec, env, signed, cycles, mode, params,
                                        record_rects=record_rects)
            sim.snaps = []
            self._recorded = sim
            return sim
        self._recorded = None
        return make

    def adopt(self, records) -> bool:
        """Take the checkpoints of the run :meth:`recorder` built (its records
        ``records``); False if no run was built (a memo hit)."""
        sim, self._recorded = getattr(self, "_recorded", None), None
        if sim is None:
            return False
        self.snaps = sim.snaps
        self.records = list(records)
        return True

    def base(self, signed, cycles) -> list:
        """Run the whole plan (signed bends (n,) rad, cycles), keeping the checkpoints;
        returns the state records."""
        sim = self._sim(signed, cycles)
        sim.snaps = []
        self.records = sim.run()
        self.snaps = sim.snaps
        return self.records

    def resume(self, c: int, signed, cycles) -> list:
        """Records of the plan whose cycles from ``c`` on are ``cycles[c:]`` (the ones
        before must equal :meth:`base`'s), from the checkpoint of cycle ``c`` (used once)."""
        n_before, sim = self.snaps[c]
        self.snaps[c] = (n_before, None)
        if sim is None:
            raise RuntimeError(f"checkpoint {c} was used already")
        sim.cycles = list(cycles[c:])
        sim.path = np.asarray(signed, float)
        sim.records = []
        sim.skip_start = True        # the checkpoint's state is solved already
        recs = sim.run()
        return self.records[:n_before] + recs


_SNAPSHOTTING = None


def _snapshotting_class():
    """The FtlSimulator subclass of :class:`CheckpointedSimulation` (built once, lazily:
    importing the simulator loads the mechanics model)."""
    global _SNAPSHOTTING
    if _SNAPSHOTTING is None:
        from .mechanics.ftl import FtlSimulator

        class _Snapshotting(FtlSimulator):
            snaps = None
            #: a resumed copy skips run()'s initial "start" state: re-solving the
            #: checkpoint's contact state can land on another equilibrium (measured after
            #: M3: a 3131 mN release state where the full run has 0)
            skip_start = False

            def solve_state(self, kind, duration):
                if self.skip_start and kind == "start":
                    self.skip_start = False
                    return None
                return super().solve_state(kind, duration)

            @property
            def cycle_index(self):
                return self._ci

            @cycle_index.setter
            def cycle_index(self, v):
                if v >= 0 and self.snaps is not None:
                    self.snaps.append((len(self.records), self._copy()))
                self._ci = v

            def _copy(self):
                # FtlSimulator.__deepcopy__ shares the model, environment, spec and
                # parameters and rebuilds its compiled-kernel context (addresses of its
                # own arrays) lazily; the records so far stay with the base run
                recs, snaps = self.records, self.snaps
                self.records, self.snaps = [], None
                try:
                    return copy.deepcopy(self)
                finally:
                    self.records, self.snaps = recs, snaps

        _SNAPSHOTTING = _Snapshotting
    return _SNAPSHOTTING


class SimulatedForceModel(MechanicsForceModel):
    """The simulator's predicted wall force (``planner.mechanics.simulate``, the model the
    plan reports), linearised by finite differences: the NLP's objective agrees with the
    prediction it is judged by.

    Why (measured, ``jsnake bench plan`` "Force-model agreement"): the CasADi force core
    (:class:`MechanicsForceModel`) models one equilibrium per stage with every FJM
    jammed at the planned bends; the simulator's peak comes from states it does not
    model (advance sub-steps where the body slides along rails whose rest angles are
    interpolated between world joints, the steer's under-bend and the slack spring-back
    that set the jammed shape, the extension friction that straightens vented FJMs), so
    the core predicted 0.3-2 % of the simulated peak and ranked candidates differently.

    Model: per stage m (states whose deployed length ``ell`` lies in (m-1, m], slots) the
    simulated peak contact force ``F_m`` (mN) and the time-weighted mean wall force, both
    of the plan's own cycles (partition, tendon commands = the cycle's bends) and FJM
    order; about the current bends ``b0`` the NLP carries ``F(b0) + J (b - b0)`` with
    ``J`` from forward differences along one direction per cycle (all slots of a cycle
    move together, which is the NLP's equal-bend constraint, so ``J`` is exact to first
    order in the feasible subspace), step ``fd_step`` rad (towards the inside of the
    bend limit).  :meth:`ChainNLP.solve`'s trust-region loop accepts a step only when
    the *simulated* merit decreases (the simulator is the acceptance test).  Cost per
    linearisation: one base run plus one partial run per cycle (cycle c re-simulated
    from a checkpoint, :class:`CheckpointedSimulation`, verified against ``simulate``).
    An unconverged simulation counts as infinite force (:meth:`true_forces`).
    ``stats`` counts simulations, resumed runs, linearisations and their time.
    """

    name = "mechanics-simulation"
    sequential = True
    expandable = True
    #: rad, forward-difference step of the sensitivities (the simulated peak is piecewise
    #: smooth: contacts switch on and off at the sub-millimetre scale)
    fd_step = math.radians(0.5)
    #: rad, initial trust radius on every bend (the loop doubles or halves it)
    trust = math.radians(3.0)
    #: refinement budget: screened partitions refined and linearisations per refinement
    #: (each costs a base run and one partial run per cycle; the loop stops earlier when
    #: the predicted reduction falls below ``ChainNLP.tol_merit``).  Measured under M3 as
    #: refitted (optimize + choose_by_simulation, search seed 0): s_sharp 729 mN with 6,
    #: 502 mN with 10 (naive 1206; CPU 6.8 -> 8.6 s); c_gentle 205 mN with either
    refine_top = 1
    max_outer = 10
    #: refine the best partition from the other warm start too (search path / centre line)
    second_start = True
    #: rad; a rejected step that halves the trust radius below this ends the refinement
    #: (a quarter of ``fd_step``: the linearisation says nothing about steps much smaller
    #: than its difference step, and the simulated peak is piecewise smooth at that scale)
    min_trust = fd_step / 4.0
    #: an accepted step that lowered the simulated merit by less than this fraction ends
    #: the refinement (:meth:`ChainNLP._solve`; 1 %, set a priori, one value tried).
    #: Measured (``jsnake plan``, 5 paper channels, after min_trust): linearisations
    #: spiral_sharp 11 -> 8 (resumes 121 -> 88, peak 299.5 -> 299.2 mN), s_gentle 6 -> 5;
    #: the other plans and all other peaks unchanged
    min_rel_gain = 0.01

    def __init__(self, problem, mode: str = "fjm", n: int | None = None):
        t0 = time.perf_counter()
        self.problem = problem
        self.mode = mode
        self.n = int(n if n is not None else len(problem.reference_bends()))
        self.K = min(self.n, problem.robot.segment_count)
        self.lim = problem.bend_limit
        self._ctx = (tuple([1] * self.n), "ES1")
        self._cache: dict = {}
        self._lin = None
        self._resume_verified = False
        self.stats = {"simulations": 0, "time_s": 0.0, "linearisations": 0}
        self.build_time_s = time.perf_counter() - t0

    def reset(self) -> None:
        """Forget everything a previous run learnt (the model is cached per problem):
        memo, linearisation, counters and the checkpoint verification."""
        self._cache.clear()
        self._lin = None
        self.mu = type(self).mu
        self._resume_verified = False
        self._kept = None
        self.stats = {"simulations": 0, "time_s": 0.0, "linearisations": 0}
        self.__dict__.pop("use_checkpoints", None)

    def simulate(self, bends, partition=None, strategy=None, *, keep_checkpoints=False):
        """(stage peaks (K,) mN, time-weighted mean wall force mN, Prediction) of the
        plan with per-slot signed bends ``bends`` (n,) rad, ``partition`` and FJM order
        ``strategy`` (default: the current context); memoised on the exact inputs.
        ``keep_checkpoints``: a simulation that runs keeps its per-cycle checkpoints (the
        last such run only), so a linearisation about these bends (:meth:`values`) starts
        its finite differences from them instead of a base run of its own."""
        part, strat = self._ctx if partition is None else (tuple(partition), strategy)
        b = np.asarray(bends, float).ravel()
        key = (b.tobytes(), part, strat)
        hit = self._cache.get(key)
        if hit is not None:
            return hit[0].copy(), hit[1], hit[2]
        th, g = split_bends(b, 2)
        order = (strategy_order(strat, self.problem.robot.fjm_count)
                 if self.mode == "fjm" else ())
        cycles = cycles_from_bends(b, part, 2, order)
        t0 = time.perf_counter()
        n0 = PREDICT_STATS["simulations"]
        # through predict()'s memo: the discrete choices and the plan stage simulate the
        # same plans again (choose_by_simulation's ES1 runs, the naive plan)
        ck = None
        if keep_checkpoints and self.use_checkpoints and part == self._ctx[0] \
                and strat == self._ctx[1]:
            ck = CheckpointedSimulation(self.problem, self.mode)
        pred = predict(self.problem, th, g, cycles, mode=self.mode,
                       strategy=strat if self.mode == "fjm" else "ES1", record_rects=False,
                       simulator=None if ck is None else ck.recorder())
        self._kept = None
        if ck is not None and pred is not None and ck.adopt(pred.steps):
            self._kept = (key, ck)
            self.stats["checkpoints_kept"] = self.stats.get("checkpoints_kept", 0) + 1
        if pred is None:
            raise SolveFailedError(f"the mechanics model could not simulate a plan of "
                                   f"{self.problem.name}.", status="simulation_failed")
        self.stats["simulations"] += PREDICT_STATS["simulations"] - n0
        self.stats["time_s"] += time.perf_counter() - t0
        sp, _mean = _stage_summary(pred.steps, self.K)
        out = (sp, 1e3 * float(pred.metrics["mean_wall_force_n"]), pred)
        if len(self._cache) >= 512:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out[0].copy(), out[1], pred

    def set_context(self, partition, strategy) -> None:
        ctx = (tuple(int(k) for k in partition), str(strategy))
        if ctx != self._ctx:
            self._lin = None
        self._ctx = ctx

    def values(self, bends, partition, strategy):
        self.set_context(partition, strategy)
        b = np.asarray(bends, float).ravel()
        f0, m0, _ = self.simulate(b)
        K, n = self.K, self.n
        J = np.zeros((K, n))
        g = np.zeros(n)
        ck = self._checkpointed(b, f0, m0)
        jobs = []                 # (cycle c, first slot j, slots k, step h, perturbed bends)
        j = 0
        for c, k in enumerate(self._ctx[0]):
            h = self.fd_step
            if np.max(b[j:j + k]) + h > self.lim:
                h = -h
            bp = b.copy()
            bp[j:j + k] += h
            jobs.append((c, j, k, h, bp))
            j += k
        done: dict = {}
        if ck is not None:
            # only cycles c.. are simulated again (the states before do not change); the
            # first resume of this model is verified against a full simulation, the rest
            # may run in a forked worker (:meth:`_forked_resumes`)
            t0 = time.perf_counter()
            todo = list(jobs)
            if not self._resume_verified and todo:
                c, _j, _k, _h, bp = todo.pop(0)
                f1, m1, ok = self._resume_checked(ck, c, bp)
                done[c] = (f1, m1)
                self.stats["resumed"] = self.stats.get("resumed", 0) + 1
                if not ok:
                    ck, todo = None, []
            if todo:
                done.update(self._forked_resumes(ck, [(c, bp) for c, _j, _k, _h, bp in todo]))
                self.stats["resumed"] = self.stats.get("resumed", 0) + len(todo)
            self.stats["time_s"] += time.perf_counter() - t0
        for c, j, k, h, bp in jobs:
            f1, m1 = done[c] if c in done else self.simulate(bp)[:2]
            # J @ (h * indicator of the cycle) = f1 - f0, spread evenly over its slots
            J[:, j:j + k] = ((f1 - f0) / (h * k))[:, None]
            g[j:j + k] = (m1 - m0) / (h * k)
        self.stats["linearisations"] += 1
        self._lin = (b.copy(), f0, m0, J, g, 0)
        return self._pack(f0, m0, J, g, b)

    #: processes for the finite-difference resumes of one linearisation (the calling
    #: process + forked workers): this attribute, else ``JSNAKE_FD_WORKERS``, else 1.
    #: The simulation is deterministic, so this changes no number (a test checks the
    #: linearisation is identical with 1 and 2 workers), only the wall clock.  Default 1:
    #: on the shared 2-core machine (load ~1.7) two workers gained nothing (s_sharp, one
    #: linearisation about the reference bends, 3 interleaved repeats: 0.60-0.90 s with
    #: 2 vs 0.60-0.85 s with 1; whole ``jsnake plan`` 9.3 s vs 8.8 s).
    fd_workers = None

    def _fd_worker_count(self) -> int:
        if self.fd_workers is not None:
            return max(1, int(self.fd_workers))
        return max(1, env_int("JSNAKE_FD_WORKERS", 1))

    def _forked_resumes(self, ck, todo) -> dict:
        """{cycle c: (stage peaks (K,) mN, mean mN)} of the perturbed bends ``bp`` of each
        ``(c, bp)`` in ``todo``, resumed from ``ck``'s checkpoints.  With more than one
        worker (:attr:`fd_workers`) the jobs are dealt round-robin (cycle c re-simulates
        cycles c.., so the costs fall with c) to forked children that send their results
        back through a pipe; the calling process runs its own share meanwhile.  A child
        that fails (or a pipe that breaks) leaves its jobs to the caller (counted in
        ``stats["fd_worker_errors"]``); any resume error falls back to a full
        simulation like :meth:`_resume_checked`."""
        import os
        import pickle
        K = self.K

        def run(share):
            out = {}
            for c, bp in share:
                f1, m1, _ok = self._resume_checked(ck, c, bp)
                out[c] = (f1, m1)
            return out

        nw = min(self._fd_worker_count(), len(todo))
        if nw <= 1 or not hasattr(os, "fork"):
            return run(todo)
        shares = [todo[i::nw] for i in range(nw)]
        kids = []
        for share in shares[1:]:
            r, w = os.pipe()
            try:
                pid = os.fork()
            except OSError:
                os.close(r)
                os.close(w)
                kids.append((None, None, share))
                continue
            if pid == 0:                      # child: simulate, send, exit at once
                os.close(r)
                code = 0
                try:
                    res = {}
                    for c, bp in share:
                        res[c] = _stage_summary(ck.resume(c, bp, self._cycles(bp)), K)
                    data = pickle.dumps(res)
                except BaseException:  # noqa: BLE001 - reported by the exit code
                    data, code = b"", 1
                try:
                    with os.fdopen(w, "wb") as fh:
                        fh.write(data)
                finally:
                    os._exit(code)
            os.close(w)
            kids.append((pid, r, share))
        out = run(shares[0])
        for pid, r, share in kids:
            res = None
            if pid is not None:
                with os.fdopen(r, "rb") as fh:
                    data = fh.read()
                _, status = os.waitpid(pid, 0)
                if status == 0 and data:
                    try:
                        res = pickle.loads(data)
                    except Exception:  # noqa: BLE001 - re-run here, counted
                        res = None
            if res is None or set(res) != {c for c, _ in share}:
                self.stats["fd_worker_errors"] = self.stats.get("fd_worker_errors", 0) + 1
                res = run(share)
            out.update(res)
        return out

    def _pack(self, f0, m0, J, g, b):
        # the parameter layout of MechanicsForceModel.build (N; 1e3 there converts to mN)
        return np.concatenate([1e-3 * f0, 1e-3 * J.reshape(-1, order="F"), [1e-3 * m0],
                               1e-3 * g, b, [self.mu]])

    #: finite differences from checkpoints (:class:`CheckpointedSimulation`); switched
    #: off for good if a base run ever differs from ``simulate`` (rel. 1e-6)
    use_checkpoints = True

    def _cycles(self, b):
        part, strat = self._ctx
        order = (strategy_order(strat, self.problem.robot.fjm_count)
                 if self.mode == "fjm" else ())
        return cycles_from_bends(b, part, 2, order)

    def _checkpointed(self, b, f0, m0):
        """A :class:`CheckpointedSimulation` whose base run at ``b`` matched ``simulate``
        (peaks ``f0`` mN, mean ``m0`` mN), or None (then every difference is a full
        simulation)."""
        if not self.use_checkpoints:
            return None
        kept, self._kept = getattr(self, "_kept", None), None
        if kept is not None and kept[0] == (np.asarray(b, float).ravel().tobytes(),
                                            *self._ctx):
            # the checkpoints of the full simulation of these bends (an accepted step):
            # that run is the prediction itself, so it matches ``simulate`` by construction
            self.stats["checkpoint_reused"] = self.stats.get("checkpoint_reused", 0) + 1
            return kept[1]
        t0 = time.perf_counter()
        ck = CheckpointedSimulation(self.problem, self.mode)
        fb, mb = _stage_summary(ck.base(b, self._cycles(b)), self.K)
        self.stats["time_s"] += time.perf_counter() - t0
        self.stats["checkpoint_bases"] = self.stats.get("checkpoint_bases", 0) + 1
        if (np.max(np.abs(fb - f0)) > 1e-6 * max(1.0, float(np.max(f0)))
                or abs(mb - m0) > 1e-6 * max(1.0, m0)):
            self.use_checkpoints = False          # never silently: counted and reported
            self.stats["checkpoint_mismatch"] = self.stats.get("checkpoint_mismatch", 0) + 1
            return None
        return ck

    def _resume_checked(self, ck, c, bp):
        """(stage peaks, mean) of bends ``bp`` resumed from checkpoint ``c``; the first
        resume of this model is compared with a full simulation (rel. 1e-4) and any
        difference or error switches checkpoints off (counted in ``stats``)."""
        K = self.K
        try:
            f1, m1 = _stage_summary(ck.resume(c, bp, self._cycles(bp)), K)
        except Exception:  # noqa: BLE001 - e.g. a simulator state that cannot be copied
            self.use_checkpoints = False
            self.stats["checkpoint_error"] = self.stats.get("checkpoint_error", 0) + 1
            f1, m1, _ = self.simulate(bp)
            return f1, m1, False
        if not self._resume_verified:
            fs, ms, _ = self.simulate(bp)
            # the resumed run re-solves the checkpoint's state once (run() starts with a
            # "start" state): measured differences <= 1e-7 mN peak, 2e-4 mN mean
            if (np.max(np.abs(fs - f1)) > 1e-4 * max(1.0, float(np.max(fs))) + 1e-3
                    or abs(ms - m1) > 1e-4 * max(1.0, ms) + 1e-3):
                self.use_checkpoints = False
                self.stats["checkpoint_mismatch"] = self.stats.get("checkpoint_mismatch",
                                                                   0) + 1
                return fs, ms, False
            self._resume_verified = True
        return f1, m1, True

    def screening_values(self, bends, partition, strategy):
        """A zero force model centred at ``bends`` (only the proximal term): screening
        solves find the feasible bends of each partition nearest the warm start, which
        the simulation then scores (:meth:`ChainNLP.solve` ends with ``true_forces``)."""
        b = np.asarray(bends, float).ravel()
        K, n = self.K, self.n
        return np.concatenate([np.zeros(K + K * n + 1 + n), b, [self.mu]])

    def true_forces(self, bends, *, keep_checkpoints: bool = False):
        """Simulated (stage peaks (K,) mN, mean mN) of the plan at ``bends``; an
        unconverged simulation (``Prediction.status``) counts as infinite force, so such
        a step or candidate is never accepted (counted in ``stats["unconverged"]``;
        measured: 8 of 56 simulations on s_sharp, all of them > 800 mN).
        ``keep_checkpoints``: see :meth:`simulate`."""
        b = np.asarray(bends, float).ravel()
        f, m, pred = self.simulate(b, keep_checkpoints=keep_checkpoints)
        if pred.status != "ok":
            self.stats["unconverged"] = self.stats.get("unconverged", 0) + 1
            return np.full_like(f, np.inf), float("inf")
        return f, m


class ClearanceForceModel(ForceModel):
    """Stand-in force model for problems the mechanics model cannot simulate (3D) or
    when its core is unavailable: a smooth wall-proximity penalty, NOT the mechanics.

    Per sample and region slot, with ``c`` the clearance beyond the required margin
    (mm; from the region constraint, exact at the wall),
    ``f = k w softplus((free - c) / w)`` (mN): it grows like ``k (free - c)`` once
    the body comes within ``free`` of the margin boundary, i.e. it keeps the body
    where a deflection of ``free`` would not touch.  Defaults k = 50 mN/mm,
    w = 0.3 mm, free = 1.25 mm.
    """

    name = "clearance-stand-in"
    fallback_reason = ""

    def __init__(self, stiffness_mN_per_mm: float = 50.0, width_mm: float = 0.3,
                 free_mm: float = 1.25):
        self.k = stiffness_mN_per_mm
        self.w = width_mm
        self.free = free_mm

    def build(self, ctx):
        # clearance of every region slot (mm): sign * (bound - g) * scale; inactive: sign 0
        P = ctx.region_params
        sign, bound, scale = P[11, :].T, P[10, :].T, P[12, :].T
        c = sign * (bound - ctx.region_g) * scale
        z = (self.free - c) / self.w
        # numerically safe softplus (no overflow far from the walls)
        sp = ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z)))
        f = self.k * self.w * sp * ca.fabs(sign)
        return {"forces": f}


_MECH_CACHE: dict = {}


#: force models by name (``optimize(force_model=...)``, ``jsnake plan --force-model``)
FORCE_MODELS = ("simulation", "core", "clearance")


def default_force_model(problem, mode: str = "fjm", n: int | None = None,
                        kind: str = "simulation") -> ForceModel:
    """The force model of the NLP: 2D problems the simulator's prediction linearised by
    finite differences (``kind="simulation"``, :class:`SimulatedForceModel`, default) or
    the CasADi force core (``"core"``, :class:`MechanicsForceModel`); cached per problem,
    mode and length.  3D problems (the mechanics model is planar) and ``"clearance"``
    get the clearance stand-in."""
    if kind not in FORCE_MODELS:
        raise BadInputError(f"unknown force model {kind!r}: use one of "
                            f"{', '.join(FORCE_MODELS)}.")
    if problem.dim != 2 or kind == "clearance":
        return ClearanceForceModel()
    n = int(n if n is not None else len(problem.reference_bends()))
    key = (problem.sha256, problem.name, mode, n, kind)
    if key not in _MECH_CACHE:
        try:
            cls = SimulatedForceModel if kind == "simulation" else MechanicsForceModel
            _MECH_CACHE[key] = cls(problem, mode, n)
        except Exception as exc:  # noqa: BLE001 - reported in the plan, never silent
            fm = ClearanceForceModel()
            fm.fallback_reason = f"mechanics force core unavailable: {type(exc).__name__}: {exc}"
            return fm
    return _MECH_CACHE[key]


def _ranks(x) -> np.ndarray:
    x = np.asarray(x, float)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    for v in np.unique(x):            # ties share their mean rank
        m = x == v
        r[m] = r[m].mean()
    return r


def spearman(a, b) -> float:
    """Spearman rank correlation of two (k,) samples (NaN if either is constant)."""
    ra, rb = _ranks(a), _ranks(b)
    if np.std(ra) == 0 or np.std(rb) == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def model_agreement(problem, mode: str = "fjm", *, steps_deg=(1.0, 3.0), n_dirs: int = 3,
                    seed: int = 0, partitions=None) -> dict:
    """How well the NLP's force objective tracks the simulator (2D problems).

    About the problem's reference bends (one segment per cycle, ES1) the
    :class:`SimulatedForceModel` linearisation ``F0 + J d`` (the model the NLP minimises
    inside its trust region) and the CasADi force core (:class:`MechanicsForceModel`) are
    compared with ``planner.mechanics.simulate`` at ``n_dirs`` random unit directions
    (seeded) scaled to every step in ``steps_deg`` (deg, max-norm; bends clipped to the
    limit), and on ``partitions`` (default: the DP candidates of the reference bends) at
    the reference bends averaged over each cycle.

    Returns dict: ``points`` [{kind, step_deg | partition, sim_mN, lin_mN, core_mN}]
    (peak wall force, mN), ``lin_ratio`` (lin / sim per perturbed point),
    ``core_ratio`` (core / sim, all points), ``spearman_lin``, ``spearman_core``
    (over the perturbed points), ``spearman_core_partitions`` (over the partitions;
    the NLP scores partitions by the simulation itself, rank correlation 1).
    """
    if problem.dim != 2:
        raise BadInputError("model_agreement needs a 2D problem (the mechanics model is "
                            "planar).")
    ref = np.asarray(problem.reference_bends(), float)
    n = ref.shape[0]
    sim = SimulatedForceModel(problem, mode, n)
    core = MechanicsForceModel(problem, mode, n)
    part1 = tuple([1] * n)
    v = sim.values(ref, part1, "ES1")
    K = sim.K
    f0 = 1e3 * v[:K]
    J = 1e3 * v[K:K + K * n].reshape(K, n, order="F")
    rng = np.random.default_rng(seed)
    lim = problem.bend_limit
    pts = []
    for step in steps_deg:
        for _ in range(n_dirs):
            d = rng.normal(size=n)
            d *= math.radians(step) / np.max(np.abs(d))
            b = np.clip(ref + d, -lim, lim)
            f, _m, _p = sim.simulate(b)
            lin = float(np.max(f0 + J @ (b - ref)))
            cf, _cm = core.true_forces(b)
            pts.append({"kind": "perturbed", "step_deg": float(step), "sim_mN": float(f.max()),
                        "lin_mN": max(lin, 0.0), "core_mN": float(cf.max())})
    if partitions is None:
        partitions = candidate_partitions([ref], 4)
    for part in partitions:
        b = ChainNLP.project_bends(ref, part, lim)
        sim.set_context(part, "ES1")
        f, _m, _p = sim.simulate(b)
        cf, _cm = core.true_forces(b)
        pts.append({"kind": "partition", "partition": list(part), "sim_mN": float(f.max()),
                    "core_mN": float(cf.max())})
    per = [p for p in pts if p["kind"] == "perturbed"]
    prt = [p for p in pts if p["kind"] == "partition"]
    s_ = np.array([p["sim_mN"] for p in per])
    return {
        "problem": problem.name, "mode": mode, "points": pts,
        "lin_ratio": [p["lin_mN"] / max(p["sim_mN"], 1e-9) for p in per],
        "core_ratio": [p["core_mN"] / max(p["sim_mN"], 1e-9) for p in pts],
        "spearman_lin": spearman([p["lin_mN"] for p in per], s_),
        "spearman_core": spearman([p["core_mN"] for p in per], s_),
        "spearman_core_partitions": spearman([p["core_mN"] for p in prt],
                                             [p["sim_mN"] for p in prt]) if len(prt) > 2
        else float("nan"),
        "simulations": sim.stats["simulations"],
    }


# =========================================================================== the NLP
def _solver_options(solver: str, opts: dict | None, warm, expand: bool = True) -> dict:
    o: dict = {"print_time": False, "expand": bool(expand)}
    if solver == "ipopt":
        o["ipopt"] = {"print_level": 0, "sb": "yes", "tol": 1e-8, "constr_viol_tol": 1e-7,
                      "acceptable_tol": 1e-6, "max_iter": 1000}
        if warm == "dual":
            # a re-solve after a region re-assignment, from the previous solution and its
            # multipliers (the constraint structure is the same; bounds and parameters moved)
            o["ipopt"].update({"mu_init": 1e-6, "warm_start_init_point": "yes",
                               "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                               "warm_start_bound_frac": 1e-6, "warm_start_slack_bound_push": 1e-6,
                               "warm_start_slack_bound_frac": 1e-6})
        elif warm:
            o["ipopt"].update({"mu_init": 1e-4, "warm_start_init_point": "no"})
        else:
            # a cold start (the first solve of a built NLP): the adaptive barrier update
            # needs 35-50 % fewer iterations on the serpentine curve (12-200 segments, same
            # objectives; bench/plan.md "Solve time against path length"); the warm
            # solves keep the monotone update from a small mu_init (adaptive measured no
            # fewer iterations there: 5 paper channels, 5090 vs 4883 in all)
            o["ipopt"]["mu_strategy"] = "adaptive"
    elif solver == "sqpmethod":
        o.update({"qpsol": "qrqp", "print_header": False, "print_iteration": False,
                  "print_status": False, "max_iter": 200, "convexify_strategy": "regularize",
                  "qpsol_options": {"print_iter": False, "print_header": False,
                                    "error_on_fail": False},
                  "tol_pr": 1e-7, "tol_du": 1e-6})
    elif solver == "feasiblesqpmethod":
        o.update({"qpsol": "qpoases", "print_header": False, "print_iteration": False,
                  "print_status": False, "max_iter": 200,
                  "qpsol_options": {"printLevel": "none", "error_on_fail": False}})
    elif solver == "blocksqp":
        o.update({"print_header": False, "print_iteration": False, "max_iter": 300,
                  "warmstart": False})
    for k, v in (opts or {}).items():
        if isinstance(v, dict) and isinstance(o.get(k), dict):
            o[k].update(v)
        else:
            o[k] = v
    return o


class ChainNLP:
    """The multiple-shooting NLP of one problem and one chain length (built once).

    ``solve(partition, strategy, warm)`` solves for one cycle partition and FJM
    order from a warm start and returns a :class:`SolveRecord`.
    """

    def __init__(self, problem, n: int, *, mode: str = "fjm", solver: str = "ipopt",
                 solver_options: dict | None = None, force_model: ForceModel | None = None,
                 weights: Weights | None = None, clearance_slack: float = 1e-4,
                 near_bends=None):
        t0 = time.perf_counter()
        if not ca.has_nlpsol(solver):
            raise BadInputError(f"unknown NLP solver {solver!r}: CasADi provides e.g. ipopt, "
                                "sqpmethod, blocksqp.")
        self.problem = problem
        self.spec = spec = problem.robot
        self.n = n = int(n)
        self.dim = dim = problem.dim
        self.mode = mode
        self.solver_name = solver
        self.solver_options = solver_options
        self.w = weights or Weights()
        self.lim = problem.bend_limit
        self.gentle = spec.bend_limit_gentle
        self.force_model = force_model or default_force_model(problem, mode, n)
        near = None
        if near_bends is not None:
            fk = chain_fk(problem, near_bends)
            near = np.concatenate([fk.poles[:, 0], 0.5 * (fk.poles[:, 0] + fk.poles[:, 1]),
                                   fk.poles[:, 1]])
        self.regions = _Regions(problem, spec.radius + problem.margin + clearance_slack,
                                near_points=near)
        C = self.C = self.regions.C
        r, L = spec.cap_radius / _S, spec.segment_length / _S
        step0, step = _step_functions(dim, r, L)
        self.d = d = 1 if dim == 2 else 2
        self.nx = nx = 3 if dim == 2 else 12
        entry = _entry_args(problem)
        B = ca.MX.sym("B", d, n)
        X = ca.MX.sym("X", nx, n)
        x_first, s_first = step0(*entry, B[:, 0])
        g_dyn = [x_first - X[:, 0]]
        samples = [s_first]
        if n > 1:
            Xn, Sn = step.map(n - 1)(X[:, :-1], B[:, 1:])
            g_dyn.append(ca.reshape(Xn - X[:, 1:], -1, 1))
            samples.append(Sn)
        S = ca.horzcat(*samples)  # 3 x S n
        N = len(SAMPLE_T) * n
        # generic region constraints
        pa = ca.SX.sym("p", 3)
        prm = ca.SX.sym("prm", _Regions.PARAM_ROWS)
        v = pa - prm[0:3]
        tt = prm[3:6]
        lat = v - ca.dot(v, tt) * tt
        gfun = ca.Function("region", [pa, prm],
                           [prm[6] * ca.dot(lat, lat) + ca.dot(prm[7:10], v)])  # mm^2 or mm
        Preg = ca.MX.sym("Preg", _Regions.PARAM_ROWS, N * C)
        g_reg = ca.reshape(gfun.map(N * C)(ca.repmat(S, 1, C), Preg), -1, 1)
        # bends
        g_norm = ca.reshape(ca.sum1(B * B), -1, 1) if dim == 3 else ca.MX(0, 1)
        g_part = ca.reshape(B[:, 1:] - B[:, :-1], -1, 1) if n > 1 else ca.MX(0, 1)
        # goal
        tip = S[:, N - 1]
        goal = ca.DM(np.asarray(problem.goal.position, float) / _S)
        g_tip = ca.sumsqr(tip - goal)
        # forces
        ctx = NLPContext(B=B, X=X, samples=S, region_g=g_reg, problem=problem, dim=dim, n=n, C=C,
                         region_params=Preg)
        fm = self.force_model.build(ctx)
        forces = ca.reshape(fm["forces"], -1, 1)
        fparam = fm.get("param")
        self.K = forces.shape[0]
        fmean = fm.get("mean")
        if fmean is None:
            fmean = ca.sum1(forces) / max(self.K, 1)
        tpk = ca.MX.sym("t_peak")
        g_epi = forces - tpk
        # objective
        theta2 = ca.sum1(B * B)
        excess = (theta2 - self.gentle ** 2) / self.gentle ** 2
        fric = ca.sum2(0.5 * (excess + ca.sqrt(excess * excess + 1e-4)))
        J_force = self.w.peak * tpk + self.w.mean * fmean + fm.get("prox", 0)
        J = 0
        if problem.bend_mode == "sharp" and self.w.friction:
            J = J + self.w.friction * fric
        appr = getattr(problem.goal, "approach", None)
        if appr is not None and self.w.approach:
            if dim == 2:
                h = X[2, n - 1]
                e3 = ca.vertcat(ca.cos(h), ca.sin(h), 0)
            else:
                e3 = X[9:12, n - 1]
            J = J + self.w.approach * (1 - ca.dot(e3, ca.DM(np.asarray(appr, float))))
        J_rest = J
        J = J_force + J_rest
        self._fparam_n = 0 if fparam is None else fparam.numel()
        pars = [ca.reshape(Preg, -1, 1)] + ([ca.reshape(fparam, -1, 1)] if fparam is not None
                                            else [])
        xvar = ca.vertcat(ca.reshape(B, -1, 1), ca.reshape(X, -1, 1), tpk)
        g = ca.vertcat(*g_dyn, g_reg, g_norm, g_part, g_tip, g_epi)
        self._nlp = {"x": xvar, "p": ca.vertcat(*pars), "f": J, "g": g}
        # index bookkeeping
        self.ix_B = slice(0, d * n)
        self.ix_X = slice(d * n, d * n + nx * n)
        self.nxv = d * n + nx * n + 1
        sizes = [nx * n, N * C, g_norm.shape[0], g_part.shape[0], 1, self.K]
        offs = np.cumsum([0] + sizes)
        self.ig = {name: slice(int(offs[i]), int(offs[i + 1])) for i, name in
                   enumerate(["dyn", "reg", "norm", "part", "tip", "epi"])}
        self.ng = int(offs[-1])
        # helper functions (numeric)
        self._eval = ca.Function("eval", [xvar, self._nlp["p"]],
                                 [S, forces, g, J, tpk, fmean, J_rest], ["x", "p"],
                                 ["S", "f", "g", "J", "t", "mean", "rest"])
        Bn = ca.MX.sym("Bn", d, n)
        xf, sf = step0(*entry, Bn[:, 0])
        Xs, Ss = [xf], [sf]
        if n > 1:
            Xa, Sa = step.mapaccum("fk", n - 1)(xf, Bn[:, 1:])
            Xs.append(Xa)
            Ss.append(Sa)
        self._fk = ca.Function("fk", [Bn], [ca.horzcat(*Xs), ca.horzcat(*Ss)])
        self._solvers: dict = {}
        self.build_time_s = time.perf_counter() - t0
        self.build_time_s += self._solver(False)[1]

    # ---- helpers
    def _solver(self, warm: bool):
        if warm not in self._solvers:
            t0 = time.perf_counter()
            opts = _solver_options(self.solver_name, self.solver_options, warm,
                                   self.force_model.expandable)
            self._solvers[warm] = ca.nlpsol(f"chain_{self.solver_name}", self.solver_name,
                                            self._nlp, opts)
            self._solvers[(warm, "t")] = time.perf_counter() - t0
        return self._solvers[warm], self._solvers[(warm, "t")]

    def bend_matrix(self, bends) -> np.ndarray:
        """(d, n) bends in NLP layout from (n,) signed (2D) or (n, 2) vectors (3D)."""
        b = np.asarray(bends, float)
        return b.reshape(1, self.n) if self.dim == 2 else b.reshape(self.n, 2).T

    def initial_x(self, bends) -> np.ndarray:
        """A consistent primal start from per-slot bends (FK of the chain)."""
        Bm = self.bend_matrix(bends)
        X, _ = self._fk(Bm)
        x = np.concatenate([Bm.reshape(-1, order="F"), np.asarray(X).reshape(-1, order="F"),
                            [0.0]])
        return x

    def bends_of(self, x) -> np.ndarray:
        """Per-slot bends from a primal vector: (n,) signed (2D) or (n, 2) (3D)."""
        Bm = np.asarray(x[self.ix_B]).reshape(self.d, self.n, order="F")
        return Bm[0].copy() if self.dim == 2 else Bm.T.copy()

    def samples_of(self, x) -> np.ndarray:
        """(S n, 3) sample points, m, from the chain FK of the bends in x."""
        _, S = self._fk(self.bend_matrix(self.bends_of(x)))
        return np.asarray(S).T * _S

    def _bounds(self, partition, region_lb, region_ub, center=None, radius=None):
        n, d = self.n, self.d
        lbx = np.full(self.nxv, -_INF)
        ubx = np.full(self.nxv, _INF)
        lbx[self.ix_B] = -self.lim
        ubx[self.ix_B] = self.lim
        if center is not None and radius is not None:   # trust region on the bends
            c = self.bend_matrix(center).reshape(-1, order="F")
            lbx[self.ix_B] = np.maximum(lbx[self.ix_B], c - radius)
            ubx[self.ix_B] = np.minimum(ubx[self.ix_B], c + radius)
        lbg = np.zeros(self.ng)
        ubg = np.zeros(self.ng)
        lbg[self.ig["reg"]] = region_lb
        ubg[self.ig["reg"]] = region_ub
        if self.dim == 3:
            lbg[self.ig["norm"]] = -_INF
            ubg[self.ig["norm"]] = self.lim ** 2
        same = np.zeros(max(n - 1, 0), bool)
        j = 0
        for k in partition:
            same[j:j + k - 1] = True
            j += k
        lp = np.where(np.repeat(same, d), 0.0, -_INF)
        up = np.where(np.repeat(same, d), 0.0, _INF)
        lbg[self.ig["part"]] = lp
        ubg[self.ig["part"]] = up
        lbg[self.ig["tip"]] = -_INF
        # 80 % of the tolerance: room for execution error at the goal
        ubg[self.ig["tip"]] = (TIP_FRACTION * self.problem.goal.tolerance / _S) ** 2
        lbg[self.ig["epi"]] = -_INF
        ubg[self.ig["epi"]] = 0.0
        return lbx, ubx, lbg, ubg

    def project(self, bends, partition) -> np.ndarray:
        """Bends averaged over each cycle of ``partition`` (the warm start's projection)."""
        return self.project_bends(bends, partition, self.lim, self.dim)

    @staticmethod
    def project_bends(bends, partition, lim: float, dim: int = 2) -> np.ndarray:
        """Per-slot bends (2D (n,), 3D (n, 2), rad) averaged over each cycle of
        ``partition`` and scaled into the bend limit ``lim`` (rad)."""
        b = np.asarray(bends, float)
        n = b.shape[0]
        b = b.reshape(n, -1)
        out = np.empty_like(b)
        j = 0
        for k in partition:
            out[j:j + k] = b[j:j + k].mean(axis=0)
            j += k
        nrm = np.linalg.norm(out, axis=1)
        scale = np.where(nrm > lim, lim / np.maximum(nrm, 1e-30), 1.0)
        out = out * scale[:, None]
        return out[:, 0] if dim == 2 else out

    #: solves whose result failed the exact clearance check and were re-solved with the
    #: sampled clearance raised by the deficit (see :meth:`solve`)
    def solve(self, partition, strategy: str = "ES1", warm_bends=None, *, x0=None,
              max_reassign: int = 4, max_outer: int | None = None,
              trust: float = math.radians(1.0), fparams=None) -> SolveRecord:
        """:meth:`_solve`, then the exact check (:func:`verify_plan`) of a successful
        result: the NLP samples 3 points per segment, and where the wall bends between
        them (measured: spiral_sharp, (2, 4, 4, 2), segment 11 at 0.413 mm against a
        0.5 mm margin, between its proximal pole and the 1/3 sample) the result is
        re-solved once with the sampled clearance raised by the deficit + 0.02 mm; if
        that fails too, the record is returned unsuccessful (status
        "verification_failed", the check's violations) -- a successful solve is always
        exactly feasible."""
        rec = self._solve(partition, strategy, warm_bends, x0=x0, max_reassign=max_reassign,
                          max_outer=max_outer, trust=trust, fparams=fparams)
        if not rec.success:
            return rec
        chk = verify_plan(self.problem, self.project(self.bends_of(rec.x), rec.partition))
        if not chk["violations"]:
            return rec
        deficit = self.problem.margin - chk["min_clearance_m"]
        if deficit > 0:
            fm = self.force_model
            fp = fparams
            if fp is None and fm.sequential:
                fp = fm.screening_values(self.project(self.bends_of(rec.x), rec.partition),
                                         rec.partition, strategy)
            old = self.regions.clr
            self.regions.clr = old + deficit + 2e-5
            try:
                rep = self._solve(partition, strategy, x0=rec.x, max_reassign=max_reassign,
                                  max_outer=1, trust=trust, fparams=fp)
            finally:
                self.regions.clr = old
            if rep.success:
                chk2 = verify_plan(self.problem,
                                   self.project(self.bends_of(rep.x), rep.partition))
                if not chk2["violations"]:
                    return dataclasses.replace(
                        rep, iterations=rec.iterations + rep.iterations,
                        solve_time_s=rec.solve_time_s + rep.solve_time_s,
                        trials=rec.trials + rep.trials)
                chk = chk2
        return dataclasses.replace(rec, success=False, status="verification_failed",
                                   violations=list(chk["violations"]))

    def _solve(self, partition, strategy: str = "ES1", warm_bends=None, *, x0=None,
               max_reassign: int = 4, max_outer: int | None = None,
               trust: float = math.radians(1.0),
               fparams=None) -> SolveRecord:
        """Solve for one partition and strategy.

        ``warm_bends`` (per-slot bends) or ``x0`` (a previous primal vector) is the
        start; region assignments are refreshed from the solution until they stop
        changing (at most ``max_reassign`` re-solves).  For a sequential force model
        (:class:`MechanicsForceModel`) a trust-region loop (radius ``trust`` rad on
        every bend, at most ``max_outer`` linearisations) accepts a step only when
        the true predicted force merit decreases; ``fparams`` overrides the first
        linearisation (screening many partitions about one point).
        """
        partition = tuple(int(k) for k in partition)
        if sum(partition) != self.n or min(partition) < 1:
            raise ValueError(f"partition {partition} does not cover {self.n} slots")
        if x0 is None:
            x = self.initial_x(self.project(warm_bends, partition))
            warm = False
        else:
            x = np.asarray(x0, float).copy()
            x[: self.nxv - 1] = self.initial_x(self.project(self.bends_of(x), partition))[:-1]
            warm = True
        fm = self.force_model
        if max_outer is None:
            max_outer = getattr(fm, "max_outer", 10)
        fm.set_context(partition, strategy)
        seq = fm.sequential
        # forces are evaluated at the bends snapped to exactly equal bends per cycle (the
        # plan's own bends, so later simulations of the plan are memo hits)
        b0 = self.project(self.bends_of(x), partition)
        fpar = fm.values(b0, partition, strategy) if fparams is None else np.asarray(fparams)
        P_reg, lb, ub, key = self.regions.assign(self.samples_of(x))
        t_total = 0.0
        iters = 0
        rounds = 0
        status = "not run"
        success = False
        trust = getattr(fm, "trust", trust)
        delta = float(trust) if seq else None
        merit = None
        start_feasible = True
        lazy_start = False
        if seq:
            fm.mu = self.mu0
            # a start projected onto a new partition is usually infeasible (tip, walls):
            # the first feasible solve is then accepted whatever its merit
            p = np.concatenate([P_reg.reshape(-1, order="F"), np.ravel(fpar)])
            g0 = np.asarray(self._eval(x=x, p=p)["g"]).ravel()
            start_feasible = not self._violations(x, g0, *self._bounds(partition, lb, ub),
                                                  skip=("epi",))
            # the start's true merit only matters for a feasible start (an infeasible
            # one accepts the first feasible solve): not evaluated otherwise (the true
            # force costs 4-160 ms per evaluation)
            # a screening solve may skip the start's merit (``screen_start_merit``
            # False, effort "fast"): its result is then accepted like a restoration
            lazy_start = (start_feasible and fparams is not None and max_outer == 1
                          and not self.screen_start_merit)
            merit = (self._true_merit(x, P_reg, fpar, partition)
                     if start_feasible and not lazy_start else float("nan"))
        outer_done = 0
        relin = False
        trials: list = []     # (model merit, true merit, step rad) of every trial step
        for _outer in range(max_outer if seq else 1):
            if relin:
                fpar = fm.values(b0, partition, strategy)
                relin = False
            outer_done += 1
            x_try = x.copy()
            P_t, lb_t, ub_t, key_t = P_reg, lb, ub, key
            ok = False
            sol = None
            for rounds in range(max_reassign + 1):  # noqa: B007
                p = np.concatenate([P_t.reshape(-1, order="F"), np.ravel(fpar)])
                out = self._eval(x=x_try, p=p)
                x_try[-1] = float(np.max(np.asarray(out["f"]))) if self.K else 0.0
                # no trust region until the iterate is feasible (restoration step)
                lbx, ubx, lbg, ubg = self._bounds(partition, lb_t, ub_t, center=b0,
                                                  radius=delta if start_feasible else None)
                dual = (sol is not None and self.dual_resolve
                        and self.solver_name == "ipopt")
                solver, _ = self._solver("dual" if dual else warm)
                t0 = time.perf_counter()
                kw = {"lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]} if dual else {}
                sol = solver(x0=x_try, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **kw)
                t_total += time.perf_counter() - t0
                st = solver.stats()
                iters += int(st.get("iter_count", 0) or 0)
                status = str(st.get("return_status", "unknown"))
                ok = bool(st.get("success", False))
                x_try = np.asarray(sol["x"]).ravel()
                warm = True
                if not ok:
                    break
                P_n, lb_n, ub_n, key_n = self.regions.assign(self.samples_of(x_try))
                if key_n == key_t:
                    break
                P_t, lb_t, ub_t, key_t = P_n, lb_n, ub_n, key_n
            if not ok:
                if not success:
                    x = x_try  # report the last iterate of a failed solve
                break
            success = True
            if not seq:
                x, P_reg, lb, ub, key = x_try, P_t, lb_t, ub_t, key_t
                break
            # trust-region acceptance on the true force
            p = np.concatenate([P_t.reshape(-1, order="F"), np.ravel(fpar)])
            pred = float(self._eval(x=x_try, p=p)["J"])
            b_new = self.project(self.bends_of(x_try), partition)
            # a re-linearisation may follow at an accepted step: its simulation keeps its
            # checkpoints for the finite differences (no separate base run)
            new_merit = self._true_merit(x_try, P_t, None, partition,
                                         keep=_outer + 1 < max_outer)
            step = float(np.max(np.abs(b_new - b0))) if b_new.size else 0.0
            if fparams is None or _outer > 0:   # a real linearisation (not screening)
                trials.append((pred, new_merit, step))
            pred_red = merit - pred
            act_red = merit - new_merit
            if not start_feasible or lazy_start or (act_red >= 0.1 * max(pred_red, 0.0)
                                                    and act_red >= -1e-9):
                restored = not start_feasible or lazy_start
                start_feasible = True
                lazy_start = False
                x, P_reg, lb, ub, key = x_try, P_t, lb_t, ub_t, key_t
                merit = new_merit
                b0 = b_new
                if not restored and pred_red > 0 and act_red > 0.75 * pred_red:
                    fm.mu = max(fm.mu / 3.0, 1.0)
                    if step > 0.9 * delta:
                        delta = min(2 * delta, self.lim)
                if not restored and (pred_red < self.tol_merit or step < 1e-5):
                    break
                # a step that gained less than this fraction of the merit ends the loop
                # (the next linearisation costs a base run + one resume per cycle)
                if not restored and act_red < float(getattr(fm, "min_rel_gain", 0.0)) * abs(
                        merit + act_red):
                    break
                relin = True      # re-linearise at the accepted point (if a step follows)
            else:
                fm.mu *= 4.0
                delta *= 0.5
                fpar = np.concatenate([np.ravel(fpar)[:-1], [fm.mu]])
                if (delta < max(1e-5, float(getattr(fm, "min_trust", 0.0)))
                        or pred_red < self.tol_merit):
                    break
        p = np.concatenate([P_reg.reshape(-1, order="F"), np.ravel(fpar)])
        out = self._eval(x=x, p=p)
        gval = np.asarray(out["g"]).ravel()
        lbx, ubx, lbg, ubg = self._bounds(partition, lb, ub)
        viol = self._violations(x, gval, lbx, ubx, lbg, ubg, skip=("epi",) if seq else ())
        if seq:
            f, mean = fm.true_forces(self.project(self.bends_of(x), partition))
            obj = self.w.peak * float(np.max(f)) + self.w.mean * mean + float(out["rest"])
        else:
            f = np.asarray(out["f"]).ravel()
            mean = float(out["mean"])
            obj = float(out["J"])
        dur = estimate_duration(self.spec, partition, mode=self.mode)
        peak = float(np.max(f)) if np.size(f) else 0.0
        total = obj + self.w.time * dur
        return SolveRecord(partition=partition, strategy=strategy, success=success,
                           status=status, iterations=iters, solve_time_s=t_total, objective=obj,
                           force_peak_mN=peak, force_mean_mN=float(mean), duration_s=dur,
                           total=total, x=x, reassignments=rounds, violations=viol,
                           outer=outer_done, trials=trials)

    #: initial proximal weight (mN/rad^2) and merit tolerance (mN) of the sequential loop
    mu0 = 3e3
    tol_merit = 0.05
    #: a screening solve (one linearisation given by ``fparams``) from a feasible start
    #: simulates the start too and keeps it if the solve's result is worse; False (effort
    #: "fast", set by :func:`optimize`) accepts the result without that simulation
    screen_start_merit = True
    #: a re-solve after a region re-assignment starts from the previous solution's
    #: multipliers too (IPOPT warm_start_init_point, mu_init 1e-6).  Measured: serpentine
    #: 200 segments 110 -> 46 iterations in 3 solves (361 -> 170 ms); 5 paper channels
    #: 4883 -> 4073 iterations per jsnake plan in all, the same plans and peaks
    dual_resolve = True

    def _true_merit(self, x, P_reg, fpar, partition=None, keep: bool = False) -> float:
        """Objective with the true (not linearised) force of a sequential model (at the
        bends snapped to ``partition`` when given); ``keep``: a simulation model keeps
        the run's checkpoints (:meth:`SimulatedForceModel.simulate`)."""
        b = self.bends_of(x)
        if partition is not None:
            b = self.project(b, partition)
        fm = self.force_model
        f, mean = (fm.true_forces(b, keep_checkpoints=True)
                   if keep and isinstance(fm, SimulatedForceModel) else fm.true_forces(b))
        p = np.concatenate([P_reg.reshape(-1, order="F"),
                            np.zeros(self._fparam_n) if fpar is None else np.ravel(fpar)])
        rest = float(self._eval(x=x, p=p)["rest"])
        return self.w.peak * float(np.max(f)) + self.w.mean * mean + rest

    def _violations(self, x, g, lbx, ubx, lbg, ubg, tol=1e-5, skip=()) -> list:
        out = []
        bx = np.maximum(lbx - x, x - ubx)
        for i in np.flatnonzero(bx > tol)[:10]:
            out.append(f"bound x[{i}] violated by {bx[i]:.3g}")
        gv = np.maximum(lbg - g, g - ubg)
        for name, sl in self.ig.items():
            if name in skip:
                continue
            v = gv[sl]
            if v.size and np.max(v) > tol:
                j = int(np.argmax(v))
                out.append(f"{name}[{j}] violated by {v[j]:.3g} (NLP units)")
        return out


def _agreement_summary(records) -> dict:
    """Model merit vs true (simulated) merit over every trust-region trial step."""
    tr = [(a, b) for r in records for a, b, _s in r.trials if b > 0 and math.isfinite(b)]
    if not tr:
        return {"trials": 0}
    ratio = np.array([a / b for a, b in tr])
    return {"trials": len(tr), "median_ratio": float(np.median(ratio)),
            "ratios": [round(float(x), 4) for x in ratio],
            "within_1_5": float(np.mean((ratio <= 1.5) & (ratio >= 1 / 1.5))),
            "spearman": spearman([a for a, _ in tr], [b for _, b in tr]) if len(tr) > 2
            else float("nan")}


# =========================================================================== partitions
def all_partitions(n: int, max_len: int) -> list[tuple[int, ...]]:
    """Every composition of n into parts 1..max_len (2^(n-1) without the cap)."""
    out: list[tuple[int, ...]] = []

    def rec(rem, acc):
        if rem == 0:
            out.append(tuple(acc))
            return
        for k in range(1, min(max_len, rem) + 1):
            acc.append(k)
            rec(rem - k, acc)
            acc.pop()
    rec(n, [])
    return out


def dp_partition(bends, max_len: int, price: float) -> tuple[int, ...]:
    """Segmented least squares: the partition minimising sum over cycles of the
    squared spread of the bends around the cycle mean (rad^2) + ``price`` per cycle.

    ``bends`` (n,) or (n, d); O(n * max_len).
    """
    b = np.asarray(bends, float).reshape(len(bends), -1)
    n = b.shape[0]
    c1 = np.vstack([np.zeros((1, b.shape[1])), np.cumsum(b, 0)])
    c2 = np.concatenate([[0.0], np.cumsum((b * b).sum(1))])
    best = np.full(n + 1, _INF)
    arg = np.zeros(n + 1, int)
    best[0] = 0.0
    for j in range(1, n + 1):
        for k in range(1, min(max_len, j) + 1):
            i = j - k
            s1 = c1[j] - c1[i]
            sse = c2[j] - c2[i] - (s1 @ s1) / k
            v = best[i] + max(sse, 0.0) + price
            if v < best[j] - 1e-15:
                best[j] = v
                arg[j] = k
    parts = []
    j = n
    while j > 0:
        parts.append(int(arg[j]))
        j -= arg[j]
    return tuple(reversed(parts))


def candidate_partitions(bend_sets, max_len: int, prices=None) -> list[tuple[int, ...]]:
    """Distinct DP partitions of every bend set in ``bend_sets`` over a range of
    cycle prices (rad^2), plus one slot per cycle, finest first."""
    if prices is None:
        prices = [1e-6, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 1.0]
    seen: dict = {}
    for bs in bend_sets:
        n = len(bs)
        seen.setdefault(tuple([1] * n), None)
        for pr in prices:
            seen.setdefault(dp_partition(bs, max_len, pr), None)
    return sorted(seen, key=len, reverse=True)


def partition_neighbours(partition, max_len: int) -> list[tuple[int, ...]]:
    """Partitions one move away: two adjacent cycles merged (if <= max_len) or one cycle
    split in two (every split point)."""
    p = list(partition)
    out = []
    for i in range(len(p) - 1):
        if p[i] + p[i + 1] <= max_len:
            out.append(tuple(p[:i] + [p[i] + p[i + 1]] + p[i + 2:]))
    for i, k in enumerate(p):
        for a in range(1, k):
            out.append(tuple(p[:i] + [a, k - a] + p[i + 1:]))
    for i in range(len(p) - 1):          # shift one slot between neighbours
        for d in (-1, 1):
            a, b = p[i] + d, p[i + 1] - d
            if 1 <= a <= max_len and 1 <= b <= max_len:
                out.append(tuple(p[:i] + [a, b] + p[i + 2:]))
    return list(dict.fromkeys(q for q in out if q != tuple(p)))


def local_partition_search(nlp: ChainNLP, best: SolveRecord, seen: dict, strategy: str,
                           max_len: int, fparams=None, rounds: int = 2, progress=None,
                           max_candidates: int | None = None):
    """First-improvement local search over partitions from ``best``: merge, split and
    shift moves (:func:`partition_neighbours`, in that order), each a warm-started
    screening solve (one linearisation, ``fparams``); at most ``max_candidates`` new
    neighbours per round (None: all).  ``seen`` maps partition -> SolveRecord and is
    updated.  Returns (best record, number of new solves)."""
    n_new = 0
    for rnd in range(max(0, int(rounds))):
        improved = False
        todo = [q for q in partition_neighbours(best.partition, max_len) if q not in seen]
        if max_candidates is not None:
            todo = todo[:max(0, int(max_candidates))]
        for i, q in enumerate(todo):
            if q in seen:
                continue
            rec = nlp.solve(q, strategy, x0=best.x, max_outer=1, fparams=fparams)
            seen[q] = rec
            n_new += 1
            if progress and (i < 10 or i == len(todo) - 1 or i % 50 == 0):
                progress(f"optimise: local search round {rnd + 1}, candidate {i + 1}/"
                         f"{len(todo)} {list(q)} {rec.status}: model peak "
                         f"{rec.force_peak_mN:.1f} mN, {rec.solve_time_s * 1e3:.0f} ms")
            if rec.success and rec.total < best.total - 1e-9:
                best = rec
                improved = True
        if not improved:
            break
    return best, n_new


def cycles_from_bends(bends, partition, dim: int, order: tuple[int, ...]) -> list[Cycle]:
    """Cycle list from per-slot bends (2D signed (n,), 3D vectors (n, 2)) and a partition."""
    b = np.asarray(bends, float)
    cycles = []
    j = 0
    for k in partition:
        blk = b[j:j + k]
        if dim == 2:
            kap = float(np.mean(blk))
            th, g = abs(kap), (math.pi if kap < 0 else 0.0)
        else:
            v = blk.mean(axis=0)
            th, g = kin.from_bend_vector(v)
            th, g = float(th), float(g)
        cycles.append(Cycle(segments=int(k), bend=th, direction=g, fjm_order=tuple(order)))
        j += k
    return cycles


def split_bends(bends, dim: int):
    """(bend magnitudes (n,), directions (n,)) from signed (2D) or vector (3D) bends."""
    b = np.asarray(bends, float)
    if dim == 2:
        return kin.signed_to_bends(b)
    return kin.from_bend_vector(b)


def warm_bends_from_search(problem, search_result) -> np.ndarray:
    """Per-slot bends of a SearchResult in the NLP layout (2D signed, 3D vectors)."""
    sb = getattr(search_result, "signed_bends", None)
    if problem.dim == 2 and sb is not None:
        return np.asarray(sb, float)
    bends = np.asarray(search_result.bends, float)
    dirs = np.asarray(search_result.directions, float)
    if problem.dim == 2:
        return np.where(np.cos(dirs) < 0, -bends, bends)
    return kin.to_bend_vector(bends, dirs)


def chain_fk(problem, bends):
    """FKResult of per-slot bends (NLP layout) with the problem's entry pose (numpy, K's FK)."""
    spec = problem.robot
    if problem.dim == 2:
        d = np.asarray(problem.entry.direction, float)
        return kin.planar_forward_kinematics(spec, np.asarray(bends, float),
                                             entry_xy=np.asarray(problem.entry.position)[:2],
                                             entry_heading=math.atan2(d[1], d[0]))
    th, g = kin.from_bend_vector(np.asarray(bends, float))
    return kin.forward_kinematics(spec, th, g, entry_position=problem.entry.position,
                                  entry_rotation=problem.entry.rotation)


# =========================================================================== plans
def naive_plan(problem, *, strategy: str = "ES1"):
    """The naive plan: the channel centre line discretised into segments (the
    problem's reference bends), one segment per cycle, extension strategy ES1.

    Returns ``(bends (n,), directions (n,), cycles, nlp_bends)`` (rad; ``nlp_bends``
    2D signed (n,) or 3D vectors (n, 2))."""
    ref = np.asarray(problem.reference_bends(), float)
    n = ref.shape[0]
    th, g = split_bends(ref, problem.dim)
    order = strategy_order(strategy, problem.robot.fjm_count)
    cycles = [Cycle(segments=1, bend=float(th[j]), direction=float(g[j]), fjm_order=order)
              for j in range(n)]
    return th, g, cycles, ref


def verify_plan(problem, bends, *, tol: float = 2e-5) -> dict:
    """Independent check of a plan's chain (numpy; K's FK, P's geometry when present).

    ``bends`` in the NLP layout.  Returns dict(min_clearance_m, tip_error_m,
    max_bend_rad, violations: list[str])."""
    fk = chain_fk(problem, bends)
    spec = problem.robot
    th, _ = split_bends(bends, problem.dim)
    viol = []
    prox, dist = fk.poles[:, 0, :], fk.poles[:, 1, :]
    try:
        from . import geometry
        clr = np.asarray(geometry.segment_clearance(problem, prox, dist, spec.radius), float)
    except NotImplementedError:
        regs = _Regions(problem, 0.0)
        t = np.linspace(0, 1, 31)
        P = (prox[:, None, :] * (1 - t)[None, :, None] + dist[:, None, :] * t[None, :, None])
        clr = regs.signed_distance(P.reshape(-1, 3)).reshape(len(prox), -1).min(1) - spec.radius
    minc = float(np.min(clr))
    if minc < problem.margin - tol:
        j = int(np.argmin(clr))
        viol.append(f"segment {j} clearance {minc * 1e3:.3f} mm < margin "
                    f"{problem.margin * 1e3:.3f} mm")
    tip_err = float(np.linalg.norm(fk.tip - np.asarray(problem.goal.position, float)))
    if tip_err > problem.goal.tolerance + tol:
        viol.append(f"tip {tip_err * 1e3:.3f} mm from the goal (tolerance "
                    f"{problem.goal.tolerance * 1e3:.3f} mm)")
    mb = float(np.max(th)) if th.size else 0.0
    if mb > problem.bend_limit + 1e-7:
        viol.append(f"bend {math.degrees(mb):.4f} deg beyond the {problem.bend_mode} limit "
                    f"{math.degrees(problem.bend_limit):.1f} deg")
    return {"min_clearance_m": minc, "tip_error_m": tip_err, "max_bend_rad": mb,
            "violations": viol, "points": fk.points}


#: Effort levels of :func:`optimize` (``jsnake plan --effort``): what each changes from
#: the defaults.  "full" (default) is the search that gives the best plans measured;
#: "fast" trades force for time (``bench/plan.md``, "Effort"): one warm start (the one
#: the simulation predicts lower, one segment per cycle), at most ``local_max`` partitions
#: of the local search, ``max_outer`` linearisations of the refinement, screening
#: solves that do not simulate their start (``ChainNLP.screen_start_merit``), and
#: ``explore`` sampled competitors in :func:`choose_by_simulation` (``jsnake plan``
#: passes it; 0, as full's default :data:`EXPLORE_SAMPLES` since M3.1).
EXPLORE_FAST = 0
EFFORTS: dict[str, dict] = {
    "full": {},
    "fast": {"second_start": False, "max_outer": 1, "local_max": 4,
             "screen_start_merit": False, "explore": EXPLORE_FAST},
}


def optimize(problem, search_result=None, mode: str = "fjm", solver: str = "ipopt", *,
             strategy: str | None = None, partitions="dp", max_cycle_segments: int = 4,
             weights: Weights | None = None, force_model: ForceModel | None = None,
             solver_options: dict | None = None, warm_bends=None, simulate: bool = True,
             raise_on_failure: bool = True, progress=None, nlp: ChainNLP | None = None,
             refine_top: int | None = None, local_rounds: int | None = None,
             max_outer: int | None = None, effort: str = "full") -> OptimizeResult:
    """Optimise bends, cycle partition and FJM order of a plan (module docstring).

    Parameters
    ----------
    problem : Problem.
    search_result : the search's SearchResult (the warm start); or give
        ``warm_bends`` (NLP layout: 2D signed (n,), 3D vectors (n, 2), rad).  With
        neither, the problem's reference bends are the start.
    mode : "fjm" or "tdcr" (tendon-only baseline; no FJM order).
    solver : CasADi nlpsol plugin name ("ipopt" default, "sqpmethod", "blocksqp").
    strategy : "ES1".."ES4" to fix the FJM order, or None to choose the best.
    partitions : "dp" (DP candidates, default), "exhaustive" (every composition
        with parts <= max_cycle_segments), "single" (one slot per cycle) or a list
        of partitions.
    max_cycle_segments : most slots one cycle may advance (the freed head is
        cantilevered on a released FJM; default 4, the paper's Fig. 3 D).
    refine_top : how many screened partitions get the full trust-region refinement
        (default: the force model's ``refine_top``, else 2).
    max_outer : linearisations per refinement (default: the force model's
        ``max_outer``, else 10).
    local_rounds : rounds of the partition local search after the DP (default 1 in
        2D, 0 in 3D).
    effort : "full" (default) or "fast" (:data:`EFFORTS`: fewer simulations, plans
        that may have a higher predicted force; explicit arguments above win).
    weights, force_model, solver_options : see :class:`Weights`, :class:`ForceModel`.
    simulate : run the mechanics simulation of the chosen plan (``predicted``).
    raise_on_failure : raise SolveFailedError (default) or return status "failed".
    progress : optional callable(str) for progress lines.

    Returns :class:`OptimizeResult`.  Raises SolveFailedError with status,
    violations and the last iterate when no candidate solves.
    """
    t_all = time.perf_counter()
    say = progress or (lambda _m: None)
    if mode not in ("fjm", "tdcr"):
        raise BadInputError(f"--mode must be 'fjm' or 'tdcr', not {mode!r}.")
    if effort not in EFFORTS:
        raise BadInputError(f"--effort must be one of {', '.join(EFFORTS)}, not {effort!r}.")
    eff = EFFORTS[effort]
    if warm_bends is None and search_result is not None:
        warm_bends = warm_bends_from_search(problem, search_result)
    if warm_bends is None:
        warm_bends = np.asarray(problem.reference_bends(), float)
    warm_bends = np.asarray(warm_bends, float)
    n = warm_bends.shape[0]
    if nlp is None:
        nlp = ChainNLP(problem, n, mode=mode, solver=solver, solver_options=solver_options,
                       force_model=force_model, weights=weights, near_bends=warm_bends)
    nlp.force_model.reset()       # the same answer as in a fresh process
    nlp.screen_start_merit = bool(eff.get("screen_start_merit", True))
    warm_source = "search" if search_result is not None else "given"
    fm0 = nlp.force_model
    other_start = None
    if isinstance(fm0, SimulatedForceModel) and mode in ("fjm", "tdcr"):
        # the search path or the designed centre line (when it is a valid plan), whichever
        # the simulation predicts lower (one segment per cycle): 2 simulations; the other
        # one is a second start of the refinement (the simulated force is rugged: on
        # s_sharp the lower start refined to 320 mN, the other to 244 mN)
        rc = reference_candidate(problem, like=warm_bends)
        if rc is not None and not np.array_equal(rc[1], warm_bends):
            s0 = "ES1" if strategy is None else str(strategy).upper()
            fs, ms, _ = fm0.simulate(warm_bends, rc[0], s0)
            fr, mr, _ = fm0.simulate(rc[1], rc[0], s0)
            other_start = ("reference", np.asarray(rc[1], float))
            if fr.max() + 0.5 * mr < fs.max() + 0.5 * ms:
                other_start = (warm_source, warm_bends)
                warm_bends = np.asarray(rc[1], float)
                warm_source = "reference"
        say(f"warm start: {warm_source} bends")
    say(f"NLP built: {n} slots, {nlp.nxv} variables, {nlp.ng} constraints, "
        f"{nlp.build_time_s * 1e3:.0f} ms")
    kmax = max(1, int(max_cycle_segments))
    if isinstance(partitions, str):
        if partitions == "dp":
            # the DP runs on the designed bends when the problem has them for this chain
            # length (the search's bends are noisy, so they split cycles needlessly)
            sets = [warm_bends]
            try:
                ref = np.asarray(problem.reference_bends(), float)
                if ref.shape == warm_bends.shape:
                    sets = [ref]
            except Exception:  # noqa: BLE001 - reference bends are optional here
                pass
            cands = candidate_partitions(sets, kmax)
        elif partitions == "exhaustive":
            cands = all_partitions(n, kmax)
        elif partitions == "single":
            cands = [tuple([1] * n)]
        else:
            raise BadInputError(f"partitions must be 'dp', 'exhaustive', 'single' or a list, "
                                f"not {partitions!r}.")
    else:
        cands = [tuple(int(k) for k in p) for p in partitions]
    if mode == "tdcr":
        strategies = ["tdcr"]
    elif strategy is not None:
        strategy_order(strategy, problem.robot.fjm_count)
        strategies = [str(strategy).upper()]
    else:
        strategies = list(STRATEGIES[: problem.robot.fjm_count])
    first = strategies[0]
    records: list[SolveRecord] = []
    fm = nlp.force_model
    if refine_top is None:
        refine_top = getattr(fm, "refine_top", 2)
    if max_outer is None:
        max_outer = eff.get("max_outer", getattr(fm, "max_outer", 10))
    local_max = eff.get("local_max")
    if local_rounds is None:      # 3D solves cost ~10x more and use the stand-in model
        local_rounds = 1 if problem.dim == 2 else 0

    def explore(wb, label, rounds):
        """Screen the candidate partitions from warm start ``wb`` (+ local search), then
        refine the best ``refine_top``; returns (best, refined)."""
        # stage 1: screen every candidate partition (for a sequential force model with
        # one parameter set about the warm start, shared by all candidates)
        fpar0 = fm.screening_values(wb, cands[0], first) if fm.sequential else None
        screened: list[SolveRecord] = []
        mine: list[SolveRecord] = []
        for i, part in enumerate(cands):
            # warm start from the previous candidate's solution (projected onto this
            # partition): a few iterations instead of a cold start
            prev = screened[-1].x if screened else None
            rec = nlp.solve(part, first, wb if prev is None else None, x0=prev,
                            max_outer=1, fparams=fpar0)
            records.append(rec)
            mine.append(rec)
            if rec.success:
                screened.append(rec)
            if progress and (i < 10 or i == len(cands) - 1 or i % 50 == 0):
                say(f"optimise ({label} start): candidate {i + 1}/{len(cands)} {list(part)} "
                    f"{rec.status}: model peak {rec.force_peak_mN:.1f} mN, "
                    f"{rec.solve_time_s * 1e3:.0f} ms")
        screened.sort(key=lambda r: r.total)
        best = screened[0] if screened else None
        if best is not None and rounds > 0 and partitions == "dp":
            seen = {r.partition: r for r in mine}
            best, n_ls = local_partition_search(nlp, best, seen, first, kmax, fpar0,
                                                rounds=rounds, progress=progress,
                                                max_candidates=local_max)
            records.extend(r for r in seen.values() if r not in records)
            screened = sorted([r for r in seen.values() if r.success], key=lambda r: r.total)
            say(f"local search over partitions: {n_ls} more candidates, best "
                f"{list(best.partition)}")
        # stage 2: refine the best few with the full trust-region loop
        refined: list[SolveRecord] = []
        if fm.sequential:
            for rec0 in screened[: max(1, int(refine_top))]:
                rec = nlp.solve(rec0.partition, first, x0=rec0.x, max_outer=max_outer)
                records.append(rec)
                if rec.success:
                    refined.append(rec)
                if rec.success and rec.total < best.total:
                    best = rec
            if best is not None:
                say(f"refined the best {min(len(screened), refine_top)} partition(s) "
                    f"({label} start): {len(best.partition)} cycles, peak "
                    f"{best.force_peak_mN:.1f} mN")
        else:
            refined = screened[: max(1, int(refine_top))]
        return best, refined

    best, refined = explore(warm_bends, warm_source, local_rounds)
    if other_start is not None and getattr(fm, "second_start", False) \
            and eff.get("second_start", True):
        best2, refined2 = explore(other_start[1], other_start[0], local_rounds)
        refined = refined + refined2
        if best2 is not None and (best is None or best2.total < best.total):
            best = best2
            warm_source = other_start[0]
    if best is not None and len(strategies) > 1 and fm.depends_on_strategy:
        for s in strategies[1:]:
            rec = nlp.solve(best.partition, s, x0=best.x)
            records.append(rec)
            if rec.success and rec.total < best.total - 1e-9:
                best = rec
        say(f"strategies {', '.join(strategies)} on the best partition: {best.strategy}")
    solver_info = {
        "name": solver, "force_model": nlp.force_model.name,
        "force_model_note": getattr(nlp.force_model, "fallback_reason", ""),
        "build_time_s": nlp.build_time_s,
        "n_solves": len(records), "n_candidates": len(cands),
        "solve_time_total_s": float(sum(r.solve_time_s for r in records)),
        "candidates": [r.summary() for r in records],
        "model_agreement": _agreement_summary(records),
        "warm_start": warm_source,
        "effort": effort,
        # the user's partition limits, which the discrete choices must keep too
        "max_cycle_segments": kmax,
        "partitions": partitions if isinstance(partitions, str) else "list",
    }
    if hasattr(fm, "stats"):
        solver_info["force_model_stats"] = dict(fm.stats)
    if best is None:
        last = records[-1]
        diag = {"status": last.status, "iterations": last.iterations,
                "violations": last.violations,
                "last_iterate_bends_deg": np.degrees(nlp.bends_of(last.x)).tolist(),
                "statuses": sorted({r.status for r in records})}
        msg = (f"the bend optimisation failed on {problem.name}: no candidate partition "
               f"solved ({len(records)} solves; last status {last.status}; "
               f"{'; '.join(last.violations[:3]) or 'no violation reported'}).  Check the "
               "problem with 'jsnake check', or try another --solver.")
        if raise_on_failure:
            raise SolveFailedError(msg, **diag)
        th, g = split_bends(nlp.bends_of(last.x), problem.dim)
        return OptimizeResult("failed", th, g, None, kin.to_bend_vector(th, g),
                              chain_fk(problem, nlp.bends_of(last.x)).points, [], (), "",
                              mode, None, {}, {**solver_info, "status": last.status},
                              {**diag, "message": msg})
    # the independent check (numpy FK + geometry) decides: the best candidate that passes
    # it is the result; candidates that fail are listed (never returned as the plan)
    ordered = [best] + sorted((r for r in records if r.success and r is not best),
                              key=lambda r: r.total)
    rejected: list[dict] = []
    chosen = None
    seen_b: list = []
    for rec in ordered:
        # snap the equal-bend cycles exactly (the NLP holds them to 1e-9)
        b_ = nlp.project(nlp.bends_of(rec.x), rec.partition)
        if any(p_ == rec.partition and np.allclose(b_, q_, atol=1e-9) for p_, q_ in seen_b):
            continue
        seen_b.append((rec.partition, b_))
        chk = verify_plan(problem, b_)
        if not chk["violations"]:
            chosen = (rec, b_, chk)
            break
        rejected.append({"partition": list(rec.partition), "strategy": rec.strategy,
                         "nlp_status": rec.status, "total": rec.total,
                         "violations": list(chk["violations"]),
                         "min_clearance_mm": 1e3 * chk["min_clearance_m"],
                         "tip_error_mm": 1e3 * chk["tip_error_m"]})
    solver_info["verification"] = {"checked": len(seen_b), "rejected": rejected}
    if rejected:
        say(f"independent check rejected {len(rejected)} NLP candidate(s): "
            f"{rejected[0]['violations'][0]}"
            + (f"; using the next-best verified candidate {list(chosen[0].partition)}"
               if chosen else ""))
    if chosen is None:
        bends = nlp.project(nlp.bends_of(best.x), best.partition)
        check = verify_plan(problem, bends)
        diag = {"status": "verification_failed", "violations": check["violations"],
                "rejected": rejected, "last_iterate_bends_deg": np.degrees(bends).tolist()}
        msg = (f"the optimised plan for {problem.name} failed the independent check "
               f"(all {len(rejected)} solved candidates): {'; '.join(check['violations'])}.")
        if raise_on_failure:
            raise SolveFailedError(msg, **diag)
        th, g = split_bends(bends, problem.dim)
        return OptimizeResult("verification_failed", th, g,
                              bends.copy() if problem.dim == 2 else None,
                              kin.to_bend_vector(th, g), check["points"], [], best.partition,
                              "", mode, None, {}, {**solver_info, "status": best.status},
                              {**diag, "message": msg, "min_clearance_m":
                               check["min_clearance_m"], "tip_error_m": check["tip_error_m"],
                               "max_bend_rad": check["max_bend_rad"]})
    if chosen[0] is not best:
        refined = [r for r in refined if r is not chosen[0]]
    best, bends, check = chosen
    th, g = split_bends(bends, problem.dim)
    order = strategy_order(best.strategy, problem.robot.fjm_count) if mode == "fjm" else ()
    cycles = cycles_from_bends(bends, best.partition, problem.dim, order)
    predicted = None
    if simulate:
        predicted = predict(problem, th, g, cycles, mode=mode,
                            strategy=best.strategy if mode == "fjm" else "ES1")
    solver_info.update({"status": best.status, "iterations": best.iterations,
                        "solve_time_s": best.solve_time_s,
                        "total_time_s": time.perf_counter() - t_all})
    return OptimizeResult(
        status="optimal",
        bends=th, directions=g, signed_bends=bends.copy() if problem.dim == 2 else None,
        bend_vectors=kin.to_bend_vector(th, g), points=check["points"], cycles=cycles,
        partition=best.partition, strategy=best.strategy if mode == "fjm" else "tdcr",
        mode=mode, predicted=predicted,
        objective={"force_peak_mN": best.force_peak_mN, "force_mean_mN": best.force_mean_mN,
                   "duration_s": best.duration_s, "total": best.total},
        solver=solver_info,
        diagnostics={"min_clearance_m": check["min_clearance_m"],
                     "tip_error_m": check["tip_error_m"], "max_bend_rad": check["max_bend_rad"],
                     "violations": check["violations"]},
        alternatives=[(r.partition, nlp.project(nlp.bends_of(r.x), r.partition))
                      for r in refined if r is not best and r.partition != best.partition])


#: memo of :func:`predict`: key -> (problem, Prediction); bounded (oldest dropped first)
_PREDICT_CACHE: dict = {}
_PREDICT_CACHE_SIZE = 256
#: predict() calls and how many were answered from the memo (for the benchmark)
PREDICT_STATS = {"calls": 0, "hits": 0, "simulations": 0, "time_s": 0.0}


def _predict_key(problem, bends, directions, cycles, mode, strategy):
    # a tendon-only execution has no FJMs: its FJM order and strategy are irrelevant
    tdcr = mode == "tdcr"
    cyc = tuple((int(c.segments), float(c.bend), float(c.direction),
                 () if tdcr else tuple(c.fjm_order)) for c in cycles)
    return (id(problem), np.asarray(bends, float).tobytes(),
            np.asarray(directions, float).tobytes(), cyc, mode, None if tdcr else strategy)


def _sim_job(problem, bends, directions, cycles, mode, strategy, record_rects):
    """Worker body of :class:`SimPool` (runs in a forked process)."""
    from . import mechanics
    try:
        return mechanics.simulate(problem, bends, directions, cycles, mode=mode,
                                  strategy=strategy, record_rects=record_rects)
    except BadInputError:
        return None


class SimPool:
    """Independent :func:`predict` calls run in forked worker processes.

    The discrete choices need several full simulations (shortlist, FJM orders, the
    other mode) that do not depend on each other; on a multi-core machine they run in
    parallel.  ``submit(...)`` (same arguments as :func:`predict`) queues a simulation;
    :func:`predict` called later with the same inputs waits for it and memoises it.
    ``workers`` defaults to ``JSNAKE_SIM_WORKERS`` or 1; with one worker (or no
    ``fork`` start method) nothing is queued and :func:`predict` simulates in the calling
    process.  The default is 1: on the project's shared 2-core machine two workers
    saved at most 0.1-0.2 s of ``jsnake plan`` wall time (none under load: median
    2.34 s vs 2.18 s on c_gentle) for +0.3 s CPU taken from the other users
    (``bench/plan.md``, row "2 simulation workers").
    A worker that fails is counted in ``PREDICT_STATS["pool_errors"]`` and its job
    re-run in the calling process.  The simulation is deterministic, so
    the pool changes no number, only the wall clock.  Use as a context manager
    (activates itself for :func:`predict`; terminates the workers on exit).
    """

    def __init__(self, workers: int | None = None):
        import multiprocessing as mp
        if workers is None:
            workers = env_int("JSNAKE_SIM_WORKERS", 1)
        self.workers = int(workers)
        self.pool = None
        self.pending: dict = {}
        if self.workers > 1 and "fork" in mp.get_all_start_methods():
            self.pool = mp.get_context("fork").Pool(self.workers)

    def submit(self, problem, bends, directions, cycles, *, mode: str = "fjm",
               strategy: str = "ES1", record_rects: bool = True) -> None:
        if self.pool is None:
            return
        key = _predict_key(problem, bends, directions, cycles, mode, strategy)
        if key in self.pending or any((key + (rr,)) in _PREDICT_CACHE
                                      for rr in (True, bool(record_rects))):
            return
        args = (problem, np.asarray(bends, float), np.asarray(directions, float),
                list(cycles), mode, strategy, bool(record_rects))
        self.pending[key] = (problem, args, self.pool.apply_async(_sim_job, args))

    def take(self, key, problem):
        """(found, Prediction) of a queued job for ``key`` (waits for it)."""
        item = self.pending.get(key)
        if item is None or item[0] is not problem:
            return False, None
        del self.pending[key]
        _p, args, job = item
        t0 = time.perf_counter()
        try:
            pred = job.get()
        except Exception:  # noqa: BLE001 - re-run here; counted, never hidden
            PREDICT_STATS["pool_errors"] = PREDICT_STATS.get("pool_errors", 0) + 1
            pred = _sim_job(*args)
        PREDICT_STATS["pool_wait_s"] = PREDICT_STATS.get("pool_wait_s", 0.0) + (
            time.perf_counter() - t0)
        PREDICT_STATS["pool_jobs"] = PREDICT_STATS.get("pool_jobs", 0) + 1
        _memo_put(key + (args[-1],), problem, pred)
        return True, pred

    def close(self) -> None:
        global _ACTIVE_POOL
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
            self.pool = None
        self.pending.clear()
        if _ACTIVE_POOL is self:
            _ACTIVE_POOL = None

    def __enter__(self):
        global _ACTIVE_POOL
        _ACTIVE_POOL = self
        return self

    def __exit__(self, *exc):
        self.close()
        return False


_ACTIVE_POOL: SimPool | None = None


def prefetch(problem, bends, directions, cycles, *, mode: str = "fjm", strategy: str = "ES1",
             record_rects: bool = True) -> None:
    """Queue a :func:`predict` on the active :class:`SimPool` (no-op without one)."""
    if _ACTIVE_POOL is not None:
        _ACTIVE_POOL.submit(problem, bends, directions, cycles, mode=mode, strategy=strategy,
                            record_rects=record_rects)


def _memo_put(key, problem, pred) -> None:
    while len(_PREDICT_CACHE) >= _PREDICT_CACHE_SIZE:
        _PREDICT_CACHE.pop(next(iter(_PREDICT_CACHE)))
    _PREDICT_CACHE[key] = (problem, pred)


def predict(problem, bends, directions, cycles, *, mode: str = "fjm", strategy: str = "ES1",
            record_rects: bool = True, simulator=None):
    """The mechanics model's prediction of a plan (``planner.mechanics.simulate``), or
    None when the mechanics model cannot simulate this problem (e.g. 3D).

    bends, directions : (n,) rad; cycles : list of Cycle.  ``record_rects=False`` skips
    the lambda_FTL rasterisation (faster; ``metrics["lambda_ftl"]`` is then NaN).
    Results are memoised per process on the exact inputs (same problem object, bends,
    directions, cycles, mode, strategy): a repeated call returns the same Prediction,
    and a call with ``record_rects=False`` is answered by a cached ``record_rects=True``
    run.  The simulation is deterministic, so the memo changes no number.
    ``simulator``: passed to ``planner.mechanics.simulate`` when a simulation runs (a
    factory of the simulator, e.g. :meth:`CheckpointedSimulation.recorder`).
    """
    PREDICT_STATS["calls"] += 1
    key = _predict_key(problem, bends, directions, cycles, mode, strategy)
    for rr in ((True,) if record_rects else (True, False)):
        hit = _PREDICT_CACHE.get(key + (rr,))
        if hit is not None and hit[0] is problem:
            PREDICT_STATS["hits"] += 1
            return hit[1]
    if _ACTIVE_POOL is not None:
        found, pred = _ACTIVE_POOL.take(key, problem)
        if found:
            return pred
    try:
        from . import mechanics
        sim = mechanics.simulate
    except (ImportError, AttributeError):
        return None
    t0 = time.perf_counter()
    try:
        kw = {} if simulator is None else {"simulator": simulator}
        pred = sim(problem, bends, directions, cycles, mode=mode, strategy=strategy,
                   record_rects=record_rects, **kw)
    except BadInputError:
        pred = None
    PREDICT_STATS["simulations"] += 1
    PREDICT_STATS["time_s"] += time.perf_counter() - t0
    _memo_put(key + (bool(record_rects),), problem, pred)
    return pred


def reference_candidate(problem, like=None):
    """(partition, NLP-layout bends) of the naive plan (designed centre line, one segment
    per cycle) when the problem has reference bends (of the shape of ``like``, if given)
    that pass :func:`verify_plan`; else None."""
    try:
        ref = np.asarray(problem.reference_bends(), float)
    except Exception:  # noqa: BLE001 - no reference bends
        return None
    if like is not None and ref.shape != np.shape(like):
        return None
    if verify_plan(problem, ref)["violations"]:
        return None
    return tuple([1] * ref.shape[0]), ref


def _candidate_job(problem, part, nb, mode: str, strategy: str):
    """(bends, directions, cycles) of candidate ``nb`` with ``part`` and ``strategy``."""
    th, g = split_bends(nb, problem.dim)
    order = strategy_order(strategy, problem.robot.fjm_count) if mode == "fjm" else ()
    return th, g, cycles_from_bends(nb, part, problem.dim, order)


def prefetch_reference(problem, mode: str = "fjm", strategy: str = "ES1") -> None:
    """Queue the naive plan's simulation (as :func:`choose_by_simulation` will ask for
    it) on the active :class:`SimPool`, e.g. while the NLP is built and solved."""
    if _ACTIVE_POOL is None or problem.dim != 2:
        return
    rc = reference_candidate(problem)
    if rc is not None:
        th, g, cyc = _candidate_job(problem, rc[0], rc[1], mode, strategy)
        prefetch(problem, th, g, cyc, mode=mode, strategy=strategy, record_rects=False)


def choose_by_simulation(problem, result: OptimizeResult, strategies=None, *,
                         weights: Weights | None = None, progress=None,
                         shortlist: int = 2, include_reference: bool = True,
                         companion: bool = False,
                         explore: int | None = None) -> OptimizeResult:

    """Make the discrete choices with the full mechanics simulation.

    The CasADi force core jams every FJM at the planned bends, so it can neither
    tell the FJM orders apart nor see how a multi-segment cycle steers several
    joints with one tendon command; the simulator can.  So the best refined NLP
    candidates (``shortlist``: the chosen one and the runner-up partition) are
    simulated with ES1 and scored like the NLP (``peak + 0.5 mean`` in mN plus the
    time term); the winner's FJM orders ES1..ES4 are then enumerated exactly (4
    candidates).  With ``include_reference`` the naive plan (the designed centre line,
    one segment per cycle) competes too when it is valid, so the result is never
    worse than it under the full model.  Returns ``result`` with the winning bends,
    cycles, ``strategy``
    and ``predicted`` (with lambda_FTL); ``solver["strategies"]`` and
    ``solver["shortlist"]`` list the simulated candidates (mN, s).  Problems the
    simulator cannot model (3D) are returned unchanged.  With an active
    :class:`SimPool` the independent simulations run in parallel; ``companion`` also
    queues the other mode's simulation of the winner (tendon-only for an FJM plan, ES1
    for a tendon-only plan), so a later :func:`predict` of it is a memo hit.
    Candidates that fail :func:`verify_plan` never compete (listed with "rejected").
    """
    w = weights or Weights()
    if result.status != "optimal":
        return result
    nf = problem.robot.fjm_count
    fjm = result.mode == "fjm"
    strategies = list(strategies or STRATEGIES[:nf]) if fjm else ["ES1"]

    def score(pred, partition):
        peak = 1e3 * float(pred.metrics["peak_wall_force_n"])
        mean = 1e3 * float(pred.metrics["mean_wall_force_n"])
        dur = estimate_duration(problem.robot, partition, mode=result.mode)
        return w.peak * peak + w.mean * mean + w.time * dur, peak, mean, dur

    cands = [(result.partition, result.signed_bends if problem.dim == 2 else
              result.bend_vectors, "nlp")]
    cands += [(p_, b_, "nlp") for p_, b_ in list(result.alternatives)[: max(0, shortlist - 1)]]
    if include_reference:
        # the designed centre line, one segment per cycle (the naive plan) when it is a
        # valid plan for this problem: the choice is then never worse than it under
        # the full model (reported as source "reference" when it wins)
        rc = reference_candidate(problem, like=cands[0][1])
        if rc is not None:
            cands.append((rc[0], rc[1], "reference"))
    # seeded random feasible plans compete too (source "sampled"; explore_candidates),
    # within the partition limits the optimisation was given: cycles of at most
    # max_cycle_segments slots, and none with --partitions single or an explicit list
    kmax = int(result.solver.get("max_cycle_segments", 4))
    if result.solver.get("partitions", "dp") in ("dp", "exhaustive"):
        cands += explore_candidates(problem, cands[0][1], explore, max_len=min(4, kmax))
    short = []
    best = best_ns = best_row = None
    chosen_fi = 0
    s0 = strategies[0]
    checks = [verify_plan(problem, nb) for _p, nb, _s in cands]
    if problem.dim == 2:
        for (part, nb, _src), chk in zip(cands, checks, strict=True):
            if not chk["violations"]:
                th, g, cyc = _candidate_job(problem, part, nb, result.mode, s0)
                prefetch(problem, th, g, cyc, mode=result.mode, strategy=s0,
                         record_rects=False)
    for (part, nb, source), chk in zip(cands, checks, strict=True):
        if chk["violations"]:
            # a candidate that fails the independent check never competes
            short.append({"partition": list(part), "source": source, "rejected":
                          list(chk["violations"])})
            if progress:
                progress(f"candidate {source} {list(part)} rejected by the independent "
                         f"check: {chk['violations'][0]}")
            continue
        th, g = split_bends(nb, problem.dim)
        order = strategy_order(s0, nf) if fjm else ()
        cycles = cycles_from_bends(nb, part, problem.dim, order)
        t0 = time.perf_counter()
        pred = predict(problem, th, g, cycles, mode=result.mode, strategy=s0,
                       record_rects=False)
        if pred is None:
            return result
        if pred.status != "ok":
            # an unconverged prediction is no evidence for a plan: it never competes (the
            # trust-region loop counts such a simulation as an infinite force too)
            short.append({"partition": list(part), "source": source,
                          "rejected": [f"prediction {pred.status}"]})
            if progress:
                progress(f"candidate {source} {list(part)} rejected: its simulation is "
                         f"{pred.status}")
            continue
        sc, peak, mean, dur = score(pred, part)
        short.append({"partition": list(part), "source": source, "peak_mN": peak,
                      "mean_mN": mean, "duration_s": dur, "score": sc,
                      "time_s": time.perf_counter() - t0})
        if progress:
            progress(f"simulated {source} {len(part)} cycles {list(part)}: peak {peak:.1f} mN, "
                     f"mean {mean:.1f} mN")
        if best is None or sc < best[0] - 1e-9:
            best = (sc, part, nb, th, g, s0, cycles)
            chosen_source = source
            best_row = short[-1]
        if source != "sampled" and (best_ns is None or sc < best_ns[0][0] - 1e-9):
            best_ns = ((sc, part, nb, th, g, s0, cycles), source, short[-1])
    if best is None:
        # no competitor passed the check with a converged simulation (optimize() checked
        # its own plan, so only unconverged predictions get here): keep the verified NLP
        # plan, and say so with the shortlist (its own prediction then reports the status)
        solver = dict(result.solver)
        solver["shortlist"] = short
        solver["discrete_choice"] = ("skipped: no candidate's simulation converged; the "
                                     "plan is the optimiser's own")
        if progress:
            progress("discrete choices skipped: no candidate's simulation converged")
        return dataclasses.replace(result, solver=solver)
    # the FJM order can reorder the ES1 ranking: when a sampled plan (explore_candidates)
    # wins it, the best NLP / reference candidate gets ES1..ES4 too, so the sampled
    # competitors never make the choice worse than it is without them (measured: s_gentle
    # without this 148.9 -> 184.2 mN; its NLP plan is best with ES2)
    finalists = [(best, chosen_source, best_row)]
    if chosen_source == "sampled" and best_ns is not None:
        finalists.append(best_ns)
    tables = {}
    _, part, nb, th, g, _s, _c = best
    # the other FJM orders are simulated with the body rectangles (lambda_FTL): the
    # winner's prediction is then the plan's own (measured 55 vs 48 ms per simulation,
    # and the winner needs no second run; every paper channel's winner is ES2..ES4)
    for fin, _src, _row in finalists:
        for s_ in strategies[1:] if fjm else []:
            prefetch(problem, fin[3], fin[4], cycles_from_bends(fin[2], fin[1], problem.dim,
                                                                strategy_order(s_, nf)),
                     mode="fjm", strategy=s_, record_rects=True)
    if companion:
        if fjm:
            prefetch(problem, th, g, _c, mode="tdcr")
        else:
            prefetch(problem, th, g, cycles_from_bends(nb, part, problem.dim,
                                                       strategy_order("ES1", nf)),
                     mode="fjm", strategy="ES1")
    for fi, (fin, src, row) in enumerate(finalists if fjm else []):
        _, part, nb, th, g, _s, _c = fin
        table = tables[fi] = []
        for s_ in strategies:
            if s_ == s0:
                table.append({"strategy": s0, "peak_mN": row["peak_mN"],
                              "mean_mN": row["mean_mN"], "time_s": row["time_s"]})
                continue
            order = strategy_order(s_, nf)
            cycles = cycles_from_bends(nb, part, problem.dim, order)
            t0 = time.perf_counter()
            pred = predict(problem, th, g, cycles, mode="fjm", strategy=s_,
                           record_rects=True)
            sc, peak, mean, _dur = score(pred, part)
            table.append({"strategy": s_, "peak_mN": peak, "mean_mN": mean,
                          "time_s": time.perf_counter() - t0})
            if pred.status != "ok":        # never chosen (see the ES1 round)
                table[-1]["rejected"] = f"prediction {pred.status}"
                if progress:
                    progress(f"strategy {s_}: rejected, its simulation is {pred.status}")
                continue
            if progress:
                progress(f"strategy {s_}: predicted peak {peak:.1f} mN, mean {mean:.1f} mN"
                         + (f" ({src} {list(part)})" if fi else ""))
            if sc < best[0] - 1e-9:
                best = (sc, part, nb, th, g, s_, cycles)
                chosen_source, chosen_fi = src, fi
        if fi and progress:
            progress(f"FJM orders of the best {src} candidate too (a sampled plan won ES1)")
    _, part, nb, th, g, s_, cycles = best
    table = tables.get(chosen_fi, [])
    pred = predict(problem, th, g, cycles, mode=result.mode,
                   strategy=s_ if fjm else "ES1")
    solver = dict(result.solver)
    solver["strategies"] = table
    if len(tables) > 1:
        solver["strategies_runner_up"] = tables[1 - chosen_fi]
    solver["shortlist"] = short
    solver["chosen_source"] = chosen_source
    obj = dict(result.objective)
    obj["duration_s"] = estimate_duration(problem.robot, part, mode=result.mode)
    check = verify_plan(problem, nb)
    if check["violations"]:    # cannot happen (every competitor was checked): never hide it
        raise SolveFailedError(f"the chosen plan for {problem.name} failed the independent "
                               f"check: {'; '.join(check['violations'])}.",
                               status="verification_failed", violations=check["violations"])
    return dataclasses.replace(
        result, bends=th, directions=g, signed_bends=nb.copy() if problem.dim == 2 else None,
        bend_vectors=kin.to_bend_vector(th, g), points=check["points"], cycles=cycles,
        partition=tuple(part), strategy=s_ if fjm else "tdcr", predicted=pred, solver=solver,
        objective=obj,
        diagnostics={**result.diagnostics, "min_clearance_m": check["min_clearance_m"],
                     "tip_error_m": check["tip_error_m"],
                     "max_bend_rad": check["max_bend_rad"],
                     "violations": check["violations"]})


#: Backwards-compatible name.
choose_strategy = choose_by_simulation

#: seeded random feasible plans that compete in :func:`choose_by_simulation` (2D; 0 = off,
#: the default).  Why the hook exists: under the M3 parameters the simulated peak was so
#: rugged that the NLP's refined S-Sharp plan reached 0.65 x the naive peak while 17 % of
#: random feasible plans beat 0.5 x (``jsnake bench plan-study`` at commit e9f4302); 16
#: sampled competitors then gave 0.26 x (706.4 -> 280.9 mN).  Why it is off: under the
#: M3.1 refit (params 10e414b) the NLP's plans win on every paper channel with or without
#: them (s_sharp 214.4, c_gentle 130.8, spiral_sharp 268.9, s_gentle 51.7, c_sharp 460.9
#: mN: identical; bench/plan_study.md: the NLP plan is within 3 % of the best of 935
#: simulated plans), at 1.0-1.7 s more CPU per plan.  Re-measure with ``jsnake bench
#: plan-study`` after a model change; ``explore=N`` turns it on per call.
EXPLORE_SAMPLES = 0
EXPLORE_SEED = 0


def explore_candidates(problem, like, count: int | None = None, *, seed: int = EXPLORE_SEED,
                       max_len: int = 4) -> list:
    """``count`` (default :data:`EXPLORE_SAMPLES`) seeded random feasible plans of a 2D
    problem as :func:`choose_by_simulation` candidates ``(partition, signed bends (n,)
    rad, "sampled")`` (:func:`planner.sampling.sample_feasible_plans`: one bend per cycle
    of at most ``max_len`` slots, each plan passes :func:`verify_plan` and the NLP's tip
    bound).  ``like``: the NLP candidate's bends (their length n is the path's); 3D
    problems (vector bends) and ``count`` 0 give []."""
    count = EXPLORE_SAMPLES if count is None else int(count)
    like = np.asarray(like)
    if problem.dim != 2 or like.ndim != 1 or count <= 0:
        return []
    key = (id(problem), like.shape[0], count, int(seed), int(max_len))
    hit = _EXPLORE_MEMO.get(key)
    if hit is None or hit[0] is not problem:   # memo: the same draws for every call
        from .sampling import sample_feasible_plans
        plans = sample_feasible_plans(problem, count, seed=seed, max_len=max_len,
                                      n=like.shape[0])
        if len(_EXPLORE_MEMO) >= 16:
            _EXPLORE_MEMO.pop(next(iter(_EXPLORE_MEMO)))
        hit = _EXPLORE_MEMO[key] = (problem, plans)
    return [(p, b.copy(), "sampled") for p, b in hit[1]]


_EXPLORE_MEMO: dict = {}


def search_path_result(problem, search_result, *, mode: str = "fjm", strategy: str = "ES1",
                       reason: str = "", failure: dict | None = None) -> OptimizeResult:
    """The verified search path as a plan, one segment per cycle (the explicit, reported
    alternative when the optimisation fails; never chosen silently).

    The search's bends are checked again by :func:`verify_plan`; a path that fails it
    raises :class:`SolveFailedError` (status "verification_failed").  Returns an
    :class:`OptimizeResult` with ``status = "search_path"``, ``partition`` (1,)*n,
    ``strategy`` (or "tdcr"), ``predicted`` None (the caller simulates),
    ``solver = {"name": "none", "status": "search_path", "reason": reason,
    "optimize_failure": failure}`` and the check's diagnostics.
    """
    if mode not in ("fjm", "tdcr"):
        raise BadInputError(f"--mode must be 'fjm' or 'tdcr', not {mode!r}.")
    nb = warm_bends_from_search(problem, search_result)
    check = verify_plan(problem, nb)
    if check["violations"]:
        raise SolveFailedError(
            f"the search path of {problem.name} failed the independent check as well: "
            f"{'; '.join(check['violations'])}; no plan was written.",
            status="verification_failed", violations=check["violations"])
    n = int(np.shape(nb)[0])
    part = tuple([1] * n)
    order = strategy_order(strategy, problem.robot.fjm_count) if mode == "fjm" else ()
    cycles = cycles_from_bends(nb, part, problem.dim, order)
    th, g = split_bends(nb, problem.dim)
    dur = estimate_duration(problem.robot, part, mode=mode)
    return OptimizeResult(
        status="search_path", bends=th, directions=g,
        signed_bends=np.asarray(nb, float).copy() if problem.dim == 2 else None,
        bend_vectors=kin.to_bend_vector(th, g), points=check["points"], cycles=cycles,
        partition=part, strategy=str(strategy).upper() if mode == "fjm" else "tdcr",
        mode=mode, predicted=None,
        objective={"force_peak_mN": float("nan"), "force_mean_mN": float("nan"),
                   "duration_s": dur, "total": float("nan")},
        solver={"name": "none", "status": "search_path", "force_model": "none",
                "reason": reason, "optimize_failure": failure or {},
                "build_time_s": 0.0, "n_solves": 0, "solve_time_total_s": 0.0,
                "solve_time_s": 0.0},
        diagnostics={"min_clearance_m": check["min_clearance_m"],
                     "tip_error_m": check["tip_error_m"], "max_bend_rad": check["max_bend_rad"],
                     "violations": []})
