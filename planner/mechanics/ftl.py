"""Quasi-static simulation of a whole FTL execution (paper Fig. 1 A2), step by step.

Each cycle (docs/mechanics.md, "The cycle"): release the first FJM; advance the
base in sub-steps while the jammed FJMs stay in the world as rails (the body
slides along them: friction); steer the new head with the tendons; jam the
first FJM (it records the joint angles: its rest shape); slacken the tendons;
for every other FJM: release, extend in sub-steps to the same depth (friction
through the bent channels), jam.  Tendon-only mode (``tdcr``): the FJMs stay
vented and ride along; per cycle the base advances and the tendons steer the
head, holding it while the body advances.

Every state is one equilibrium of :class:`~planner.mechanics.chain.ChainModel`
with a duration (the time weight of the paper's "mean force while passing").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..settings import env_flag
from .chain import SAMPLE_T, ChainModel, smooth_pos

_GENTLE = math.radians(10.0)
_SERVO_TOL = 1e-11   # rad, head angle tolerance of the steering servo
_SERVO_CAP_TOL = 1e-7  # relative tension tolerance when the servo stops at the cap (0.3 uN at 3 N)
# m: a ring no segment spans is felt by the nearest free segment end within this distance
# of its centre (the ring is 3 mm thick, so that end lies inside the ring's material): the
# gap between two rolling caps (0.79 mm at 15 deg), the tip, and the neighbour of a
# segment that spans two rings and takes the later one
RING_GAP_REACH = 1e-3
_ASSIGN_ROUNDS = 4     # solve / re-assign rounds per state (then one more solve if still moving)
_MODEL_CACHE: dict = {}


def get_model(spec, n: int, n_rims: int, params) -> ChainModel:
    """A cached :class:`ChainModel` (building one takes ~0.1 s)."""
    key = (spec, int(n), int(n_rims), float(params.k_contact), float(params.contact_smoothing))
    m = _MODEL_CACHE.get(key)
    if m is None:
        m = ChainModel(spec, n, n_rims, params.k_contact, params.contact_smoothing)
        _MODEL_CACHE[key] = m
    return m


def wait_compiled_models(timeout: float = 300.0) -> bool:
    """Wait for the background C compilation of every cached model (benchmarks measure
    compiled code); True if all of them use their compiled library."""
    return all([m.wait_compiled(timeout) for m in list(_MODEL_CACHE.values())])


@dataclass
class FjmState:
    """Book-keeping of one FJM: jammed?, depth (slots from the entry), rest angles per
    world joint (rad, recorded when jammed), jam history [(cycle, depth, rest copy)]."""

    index: int
    azimuth: float
    jammed: bool = True
    depth: float = 0.0
    rest: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history: list = field(default_factory=list)


@dataclass
class StateRecord:
    """One quasi-static state: step kind, cycle index, deployed length (slots), tip route
    arc length (m), phase (1..), duration (s), joint angles q (m_j,) rad proximal first,
    joint contact points (m_j+1, 2) m (entry stub pole first, tip last), per-ring per-body-
    segment force (n_rings, N) N, passing mask (n_rings, N) bool, total wall force N, the
    largest single contact force N, tendon tension N and the equilibrium residual."""

    kind: str
    cycle: int
    ell: float
    tip_s: float
    phase: int
    duration: float
    q: np.ndarray
    points: np.ndarray
    ring_force: np.ndarray
    passing: np.ndarray
    wall_force: float
    peak_force: float
    tension: float
    residual: float
    body_rects: np.ndarray = None


def fjm_passage(bend, twist, psi, radius):
    """Eq. (1): passage length (m) between channel outlets of adjacent segments."""
    phi = np.arctan(np.tan(psi) * np.cos(twist))
    return 2 * radius * (1 - np.cos(psi) / np.cos(phi) * np.cos(phi - bend / 2))


def fjm_friction(spec, params, bend, azimuth_rel):
    """Sliding friction (N) of one FJM through one joint passage of bend ``bend`` (rad,
    >= 0), the FJM channel at ``azimuth_rel`` = channel azimuth - bend direction (rad).

    ``f_base + f_theta * bend + f_off * (l(theta') - l(10 deg))``, ``theta' = 10 deg +
    sp(bend - 10 deg)``: grows with the bend and, beyond the gentle 10 deg bend, with the
    growth of the passage length of eq. (1) (the paper's "increased offset introduces
    additional friction", Sec. V-B)."""
    # bends beyond 10 deg only: theta' = 10 deg + sp(theta - 10 deg); the passage length of
    # eq. (1) grows monotonically there for every FJM channel (inner and outer side)
    over = _GENTLE + smooth_pos(np.asarray(bend, float) - _GENTLE, 1e-3)
    lb = fjm_passage(over, azimuth_rel, spec.fjm_polar, spec.cap_radius)
    l10 = fjm_passage(_GENTLE, azimuth_rel, spec.fjm_polar, spec.cap_radius)
    excess = np.maximum(lb - l10, 0.0)
    return (params.fjm_friction_base + params.fjm_friction_per_rad * bend
            + params.fjm_offset_friction * excess)


def fjm_friction_mean(spec, params, bend):
    """Sliding friction (N) of one FJM through one joint passage of bend ``bend`` (rad,
    >= 0, any shape), the same for every FJM: :func:`fjm_friction` averaged over the
    channel azimuths of ``spec`` (bend direction 0).

    Assumption (docs/mechanics.md): the friction of a 4 mm FJM forced through a kinked
    4.5 mm channel is set by the kink (the joint bend, equal for all four channels); the
    eq. (1) passage growth beyond 10 deg measures how the paper's "offset" grows with
    the bend, averaged over the channels.  A side-dependent friction (the outer channels'
    passages grow 3.6x more than the inner ones) makes the extension order matter far
    more than Table II shows ("the forwarding order of FJMs has only a minor impact",
    Sec. V-B)."""
    azs = np.asarray(spec.fjm_azimuths, float)
    # one broadcast call (rows: channels), summed row by row as sum() over the channels
    # did (bit-identical; speed, issue 4): (n_fjm, ...) -> (...)
    fr = fjm_friction(spec, params, np.asarray(bend, float)[None, ...],
                      azs.reshape((-1,) + (1,) * np.ndim(bend)))
    return fr.sum(0) / len(azs)


class FtlSimulator:
    """Runs one FTL execution of a planar chain along signed path bends (see module doc)."""

    def __init__(self, spec, env, signed_bends, cycles, mode, params, record_rects=False,
                 reference=None):
        self.spec, self.env, self.params = spec, env, params
        # reference=True: the plain numerics (Python Newton loop on CasADi's VM, numpy
        # sample assignment) that the fast path is tested against; None: the environment
        # variable JSNAKE_MECH_REFERENCE=1 decides (so simulate() can be switched too)
        if reference is None:
            reference = env_flag("JSNAKE_MECH_REFERENCE")
        self.reference = bool(reference)
        self.L = spec.segment_length
        self.path = np.asarray(signed_bends, float)
        self.n_path = len(self.path)
        self.N = min(spec.segment_count, self.n_path)
        self.cycles = list(cycles)
        self.mode = mode
        self.record_rects = record_rects
        self.rings = env.rings
        self.model = get_model(spec, self.N, 2 * len(self.rings), params)
        self.sl = self.model.sl
        self.base_p = self._static_params()
        self.ell = 0.0
        self.z_by_body = {}     # body joint id -> angle (warm start)
        self.wall_friction = False
        self._ring_of = np.full(self.N, -1)
        self._ev_cache = None
        self.tube_extra = 0.0   # m added to the tube radius (paper rig: rings narrowest)
        self.fn_by_body = {}    # body segment id -> last sample contact forces (N)
        self.phi_by_body = {}   # body segment id -> last heading (rad)
        self.T = np.zeros(2)
        self.records: list[StateRecord] = []
        self.max_residual = 0.0
        self.unconverged = 0
        self.servo_unconverged = 0          # steering servo runs that hit max_iter
        self.unsettled = 0                  # states whose sample assignment never settled
        self.fjms = [FjmState(i + 1, az, rest=np.zeros(self.n_path + 1))
                     for i, az in enumerate(spec.fjm_azimuths)]
        self.riding = set()      # FJM indices carried with the body (released)
        if mode == "tdcr":
            # "the prototype without activating the FJMs" (Sec. V-B): all vented, carried
            for f in self.fjms:
                f.jammed = False
                self.riding.add(f.index)
        self.tendon_pull = np.zeros(2)      # m drawn in, left and right tendon
        self.tendon_held = np.zeros(2)      # 1 = length held by its motor, 0 = loose
        self.cycle_index = -1
        self.loads = None

    #: per-object caches of the fast numerics (ctypes handles, buffer addresses): never
    #: copied or pickled -- a copy rebuilds its own (planner.optimize deep-copies
    #: simulators as checkpoints)
    _FAST_CACHES = ("_akern", "_solve_ptrs")

    def __getstate__(self):
        st = self.__dict__.copy()
        for k in self._FAST_CACHES:
            st.pop(k, None)
        return st

    # ------------------------------------------------------------------ params
    def _static_params(self):
        sl, p = self.sl, self.model.empty_params()
        e = self.env.entry
        p[sl["base"]] = [e[0], e[1], e[2]]
        p[sl["weight"]] = self.params.segment_mass * self.env.gravity
        return p

    def _joint_world(self):
        """(m_j, s_first in slots, u (m_j,) world positions of the chain joints in slots;
        read-only, the same array while ``ell`` stays)."""
        jw = self.__dict__.get("_jw")
        if jw is not None and jw[0] == self.ell:
            return jw[1]
        mj = int(math.floor(self.ell + 1e-9))
        mj = min(mj, self.N)
        frac = self.ell - mj
        u = frac + np.arange(mj)
        u.flags.writeable = False
        self._jw = (self.ell, (mj, frac, u))
        return mj, frac, u

    def _joint_stiffness(self, mj, u):
        """Per-joint stiffness parameters of the chain for the deployed joints u (mj,)
        slots: ``(K, Q, Kt, Qt, dbt)``, each (N,) (N m/rad, rad, N m/rad, rad, rad; K = 1
        and the rest 0 beyond the deployed joints): body plus full-span FJMs, their
        stiffness-weighted rest angle, and the rail tips with their weighted rest and
        dead band (from :meth:`_fjm_terms_loop` on the reference path, else
        :meth:`_fjm_terms_vec`: the same products and sums in the same order).

        Fast path: the same FJM state as the last call (the servo's re-solves, slack
        after jam, steer after advance) returns the same (read-only) arrays; the rest
        shapes are compared by identity (``FjmState.rest`` is replaced by :meth:`_jam`,
        never written in place; the memo holds them, so no id is reused)."""
        if self.reference:
            return self._stiffness_from(mj, *self._fjm_terms_loop(u))
        fj = self.fjms
        # u is a function of ell (_joint_world)
        key = (self.ell, mj, len(u), tuple(
            (f.jammed, f.depth, f.index in self.riding) for f in fj))
        memo = getattr(self, "_fjm_memo", None)
        if (memo is None or memo[0] != key or len(memo[1]) != len(fj)
                or not all(a is f.rest for a, f in zip(memo[1], fj, strict=True))):
            out = self._stiffness_from(mj, *self._fjm_terms_vec(u))
            for a in out:
                a.flags.writeable = False
            memo = self._fjm_memo = (key, tuple(f.rest for f in fj), out)
        return memo[2]

    def _stiffness_from(self, mj, Kf, KQ, Kt, KQt, KDt):
        """:meth:`_joint_stiffness` from the FJM terms (:meth:`_fjm_terms_loop` / `_vec`)."""
        n = self.N
        K = np.ones(n)
        K[:mj] = self.params.k_body + Kf
        Q = np.zeros(n)
        Q[:mj] = KQ / K[:mj]
        # rail tips with their dead band (additive, M3)
        Kt_, Qt_, Dt_ = np.zeros((3, n))
        Kt_[:mj] = Kt
        nz_ = Kt > 0
        if self.reference:
            Qt_[:mj][nz_] = KQt[nz_] / Kt[nz_]
            Dt_[:mj][nz_] = KDt[nz_] / Kt[nz_]
        elif nz_.any():
            # the same quotients where Kt > 0, zeros elsewhere (speed, issue 4)
            np.divide(KQt, Kt, out=Qt_[:mj], where=nz_)
            np.divide(KDt, Kt, out=Dt_[:mj], where=nz_)
        return K, Q, Kt_, Qt_, Dt_

    def _fjm_terms_vec(self, u):
        """:meth:`_fjm_terms_loop` on (n_fjm, len(u)) arrays: every expression of the loop
        evaluated row-wise, the rows summed in FJM order (a released FJM's row adds exact
        zeros to the jammed-only sums).  Keep in step with the loop version:
        tests/test_mechanics_numerics.py compares the two."""
        kj, kr = self.params.k_jammed, self.params.k_released
        n = len(u)
        half = 0.5 * float(self.params.fjm_channel_play)
        fj = self.fjms
        depth = np.array([self.ell if f.index in self.riding else f.depth for f in fj],
                         float)
        jam = np.array([f.jammed for f in fj], bool)[:, None]
        phi = np.minimum(np.maximum(depth[:, None] - u[None, :], 0.0), 1.0)
        rest = np.zeros((len(fj), n))
        # the rest shape up to the FJM's depth, zeros beyond (n_path + 2), kept per FJM
        # while its rest array (replaced by _jam, never written in place) and depth stay
        ec = self.__dict__.get("_ext_cache")
        if ec is None:
            ec = self._ext_cache = {"grid": np.arange(self.n_path + 2).astype(float)}
        grid = ec["grid"]
        for i, f in enumerate(fj):
            if f.jammed:
                nd = int(math.floor(float(depth[i]) + 1e-9))
                c = ec.get(i)
                if c is None or c[0] is not f.rest or c[1] != nd:
                    ext = np.zeros(self.n_path + 2)
                    ext[:nd] = f.rest[:nd]
                    c = ec[i] = (f.rest, nd, ext)
                rest[i] = np.interp(u, grid, c[2])
        if half > 0.0:
            tip = (phi > 0.0) & (phi < 1.0 - 1e-9) & jam
        else:
            tip = np.zeros(phi.shape, bool)
        pkj = phi * kj
        if not tip.any():
            # no rail tip inside a segment (every state but the advance sub-steps): the
            # tip rows are zeros (their sums 0, up to the sign of zero: only read where
            # Kt > 0), full = jam
            red = np.add.reduce
            return (red(np.where(jam, pkj, phi * kr), axis=0),
                    red(np.where(jam, pkj * rest, 0.0), axis=0),
                    np.zeros(n), np.zeros(n), np.zeros(n))
        full = jam & ~tip
        kt = np.where(tip, pkj, 0.0)
        db = np.where(tip, half / np.maximum(phi * self.L, 1e-9) - half / self.L, 0.0)
        red = np.add.reduce
        return (red(np.where(full, pkj, np.where(jam, 0.0, phi * kr)), axis=0),
                red(np.where(full, pkj * rest, 0.0), axis=0), red(kt, axis=0),
                red(kt * rest, axis=0), red(kt * db, axis=0))

    def _fjm_terms_loop(self, u):
        """Stiffness and stiffness-weighted rest of every FJM at chain joints u (slots).

        Returns ``(K, KQ, Kt, KQt, KDt)`` (each (len(u),)): N m/rad and N m of the FJMs
        that span the joint's distal segment fully (and of every vented FJM), and of the
        jammed rails whose tip lies inside it (overlap ``phi L``, ``0 < phi < 1``), with
        their stiffness-weighted dead band ``KDt`` (N m; dead band = c/2 / (phi L) -
        c/2 / L, c = ``fjm_channel_play``: the free tilt of the segment about a rail
        that enters its channel by only ``phi L``, beyond the play of a full overlap,
        docs/mechanics.md "jammed FJM")."""
        kj, kr = self.params.k_jammed, self.params.k_released
        n = len(u)
        Ksum, KQ = np.zeros(n), np.zeros(n)
        Kt, KQt, KDt = np.zeros(n), np.zeros(n), np.zeros(n)
        half = 0.5 * float(self.params.fjm_channel_play)
        for f in self.fjms:
            depth = self.ell if f.index in self.riding else f.depth
            phi = np.minimum(np.maximum(depth - u, 0.0), 1.0)
            if f.jammed:
                ext = np.zeros(self.n_path + 2)
                nd = int(math.floor(depth + 1e-9))
                ext[:nd] = f.rest[:nd]
                rest = np.interp(u, np.arange(len(ext)), ext)
                tip = (phi > 0.0) & (phi < 1.0 - 1e-9) & (half > 0.0)
                full = ~tip
                Ksum += np.where(full, phi * kj, 0.0)
                KQ += np.where(full, phi * kj * rest, 0.0)
                kt = np.where(tip, phi * kj, 0.0)
                db = np.where(tip, half / np.maximum(phi * self.L, 1e-9) - half / self.L, 0.0)
                Kt += kt
                KQt += kt * rest
                KDt += kt * db
            else:
                Ksum += phi * kr
        return Ksum, KQ, Kt, KQt, KDt

    def _param_consts(self):
        """Per-simulator constants of :meth:`_params` (built once): the parameter slices
        and, per number of deployed joints m (0..N), the seg_on and tendon-coupling
        slices as rows (N + 1, N)."""
        pc = getattr(self, "_pc", None)
        if pc is None:
            sl, n = self.sl, self.N
            on = np.tril(np.ones((n + 1, n)), -1)          # row m: 1 for i < m
            tc = on * self.params.tendon_coupling
            tc[on == 0] = 0.0
            pc = self._pc = (tuple(sl[k] for k in (
                "K", "Q", "Kt", "Qt", "dbt", "seg_on", "s_first", "tc", "steer", "pull",
                "kt", "load_F", "load_m")), on, tc)
        return pc

    def _params(self, q_guess):
        """The model's parameter vector (layout.size,) for the current state: the
        static part, joint stiffness and rest angles (body + FJMs), deployed segments,
        entry stub length (m), tendon coupling / hold / pull (m) / stiffness, and the
        dead loads of sliding FJMs.  Returns ``(P, m_j, u (m_j,) slots)``."""
        P = self.base_p.copy()
        mj, frac, u = self._joint_world()
        (sK, sQ, sKt, sQt, sD, son, ss, stc, sst, spu, skt, sLF, sLm), on, tc = \
            self._param_consts()
        P[sK], P[sQ], P[sKt], P[sQt], P[sD] = self._joint_stiffness(mj, u)
        P[son] = on[mj]
        P[ss] = frac * self.L
        # tendon (anchored in the tip segment: one tension through every deployed joint)
        P[stc] = tc[mj]
        P[sst] = self.tendon_held if mj else 0.0
        P[spu] = self.tendon_pull
        P[skt] = self.params.k_tendon
        # dead loads
        if self.loads is not None:
            F, mom = self.loads
            P[sLF] = F.ravel()
            P[sLm] = mom
        return P, mj, u

    def _ring_arrays(self):
        """Per-ring arrays (built once): route arc length s (nr,) m, half thickness (nr,)
        m, centre (nr, 2) m, in-plane normal of the axis (nr, 2), inner radius (nr,) m."""
        ra = getattr(self, "_ra", None)
        if ra is None:
            rings = self.rings
            ra = (np.array([r.s for r in rings], float),
                  np.array([0.5 * r.thickness for r in rings], float),
                  np.array([r.centre for r in rings], float).reshape(-1, 2),
                  np.array([(-r.axis[1], r.axis[0]) for r in rings], float).reshape(-1, 2),
                  np.array([r.inner_radius for r in rings], float),
                  np.asarray(SAMPLE_T, float) * self.L)
            self._ra = ra
        return ra

    def _samples(self, ev, mj):
        """World positions (mj S, 2) m of the body samples of report ``ev`` and the unit
        tangents (mj, 2) of the deployed segments."""
        phi = ev["phi"][:mj, 0]
        tdir = np.stack([np.cos(phi), np.sin(phi)], 1)
        tl = self._ring_arrays()[5]
        X = (ev["pm"][:mj, None, :] + tl[None, :, None] * tdir[:, None, :]).reshape(-1, 2)
        return X, tdir

    def _assign(self, P, z, mj, ev=None):
        """Assign body samples to tube pieces and set wall weights (fixed during a solve).
        ``ev``: a report of the model at ``z`` (its geometry does not depend on the wall
        parameters), to save an evaluation.  Returns (idx (N S,) tube sample of every body
        sample (0 where not deployed), s (N S,) m their route arc length).

        Fast path (not ``reference``): the report and the assignment in one compiled call
        (or the assignment alone when ``ev`` is given); :meth:`_assign_py` is the numpy
        reference, also used when a sample needs the global search."""
        fast = not self.reference and mj
        if ev is None:
            if fast:
                out = self._report_assign(P, z, mj)
                if out is not None:
                    return out
            ev = self.model.evaluate(z, P, reference=self.reference)
        if fast:
            out = self._assign_fast(P, mj, ev)
            if out is not None:
                return out
        return self._assign_py(P, mj, ev)

    def __deepcopy__(self, memo):
        """A copy that continues the execution independently (the optimiser resumes copies
        taken at cycle starts).  The model, environment, spec and parameters are shared
        (read-only; the compiled model holds ctypes handles); the fast path's caches
        (``_FAST_CACHES``: ctypes handles and addresses of this simulator's arrays, which
        a copy must neither write into nor read from) are rebuilt lazily."""
        import copy
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for o in (self.model, self.env, self.spec, self.params):
            memo.setdefault(id(o), o)
        for k, v in self.__dict__.items():
            if k not in self._FAST_CACHES:
                new.__dict__[k] = copy.deepcopy(v, memo)
        return new

    def _fast_ctx(self):
        """Arrays and addresses the compiled assignment needs (built once per simulator),
        or None if there is no compiled kernel."""
        kc = getattr(self, "_akern", None)
        if kc is None:
            from .chain import assign_state_kernel
            from .env import _KERN_BY_ENV
            fn = assign_state_kernel()
            env = self.env
            if fn is not None:
                env._assign_fast(env.pts[:1], env.s[:1], 1)     # builds the env's arrays
            if fn is None or env not in _KERN_BY_ENV:
                kc = (None,)
            else:
                S = len(SAMPLE_T)
                ra = tuple(np.ascontiguousarray(a, float) for a in self._ring_arrays())
                T = np.asarray(SAMPLE_T, float)
                off = np.array([self.sl[k].start for k in (
                    "ring_t", "ring_c", "ring_n", "ring_R", "ring_w", "samp_a", "samp_n",
                    "samp_R", "samp_w")], np.int64)
                bufs = (np.zeros(self.N * S, np.int64), np.zeros(self.N * S),
                        np.zeros((self.N * S, 2)), np.zeros(self.N, np.int64))
                eptrs = _KERN_BY_ENV[env][2]
                k = int(math.ceil(0.008 / env._ds))
                ints = (self.N, S, k, len(env.s), len(self.rings))
                ctx = np.array([T.ctypes.data, ra[5].ctypes.data, *eptrs,
                                *(a.ctypes.data for a in ra[:5]), off.ctypes.data, *ints],
                               np.int64)
                dctx = np.array([self.L, self.tube_extra, RING_GAP_REACH])
                keep = (ra, T, off, bufs, _KERN_BY_ENV[env])
                kc = (fn, keep, k, len(env.s), eptrs, T.ctypes.data, ra[5].ctypes.data,
                      tuple(a.ctypes.data for a in ra[:5]), off.ctypes.data,
                      tuple(b.ctypes.data for b in bufs), bufs, ctx, dctx,
                      ctx.ctypes.data, dctx.ctypes.data)
            self._akern = kc
        return None if kc[0] is None else kc

    def _take_assignment(self, mj, bufs):
        idx, s, X, rk = bufs[0].copy(), bufs[1].copy(), bufs[2].copy(), bufs[3].copy()
        self._ring_of = rk
        self._last_s = s
        self._last_X = X[: mj * len(SAMPLE_T)]
        return idx, s

    def _report_assign(self, P, z, mj):
        """:meth:`_assign` without a report: report and assignment in one compiled call
        of the model library; None if that is not available."""
        kc = self._fast_ctx()
        if kc is None or not P.flags.c_contiguous or P.dtype != np.float64:
            return None
        bptr, bufs, dctx = kc[9], kc[10], kc[12]
        dctx[1] = self.tube_extra
        out = self.model._numeric().report_assign(z, P, kc[13], kc[14], mj, self.ell - mj,
                                                  bptr)
        if out is None:
            return None
        ev, rc = out
        if rc != 0:
            return self._assign_py(P, mj, ev)
        return self._take_assignment(mj, bufs)

    def _assign_fast(self, P, mj, ev):
        """:meth:`_assign` for a given report in the compiled kernel; None to fall back
        to numpy."""
        kc = self._fast_ctx()
        if kc is None or not P.flags.c_contiguous or P.dtype != np.float64:
            return None
        fn, _keep, k, M, eptrs, Tp, tlp, rptr, offp, bptr, bufs = kc[:11]
        pm = np.ascontiguousarray(ev["pm"])
        phi = np.ascontiguousarray(ev["phi"])
        nr = len(self.rings)
        rc = fn(mj, self.N, len(SAMPLE_T), Tp, tlp, self.ell - mj, self.L,
                pm.ctypes.data, phi.ctypes.data, k, M, *eptrs, nr, *rptr, self.tube_extra,
                RING_GAP_REACH,
                P.ctypes.data, offp, *bptr)
        if rc != 0:
            return None
        return self._take_assignment(mj, bufs)

    def _solve(self, z, P, mj):
        """Equilibrium from ``z`` with parameters ``P``: ``(z, max |residual|, report at
        (z, P), largest displacement (m) of a body sample since the assignment)``; one
        compiled call on the fast path."""
        if not self.reference:
            lx = self._last_X
            ptrs = getattr(self, "_solve_ptrs", None)
            if ptrs is None or ptrs[0] is not lx:
                if not (lx.flags.c_contiguous and lx.dtype == np.float64):
                    lx = self._last_X = np.ascontiguousarray(lx, float)
                ptrs = self._solve_ptrs = (lx, lx.ctypes.data,
                                           self._ring_arrays()[5].ctypes.data)
            out = self.model._numeric().solve_report(z, P, 1e-9, 80, mj, len(SAMPLE_T),
                                                     ptrs[2], ptrs[1])
            if out is not None:
                return out
        z, res = self.model.solve(z, P, reference=self.reference)
        ev = self.model.evaluate(z, P, reference=self.reference)
        Xn = self._samples(ev, mj)[0]
        return z, res, ev, float(np.max(np.abs(Xn - self._last_X)))

    def _assign_py(self, P, mj, ev):
        """The numpy reference of :meth:`_assign`."""
        sl, env = self.sl, self.env
        rs, rh, rcen, rnrm, rrad, tl = self._ring_arrays()
        X, tdir = self._samples(ev, mj)
        S = len(SAMPLE_T)
        frac = self.ell - mj
        u = frac + np.arange(mj)
        s_guess = ((u[:, None] + np.asarray(SAMPLE_T)[None, :]) * self.L).ravel()
        idx_a, s_a, _lat, ok = env.assign(X, s_guess=s_guess, window=0.008,
                                            reference=self.reference)
        nS = self.N * S
        idx = np.zeros(nS, int)
        idx[: mj * S] = idx_a
        s = np.zeros(nS)
        s[: mj * S] = s_a
        w = np.zeros(nS)
        w[: mj * S] = ok
        # rings: the segment passing a ring gets a sample at the ring's axial position;
        # tube samples inside a ring's thickness are covered by it (a segment passing two
        # rings takes the later one)
        rt = np.zeros(self.N)
        rc = np.zeros((self.N, 2))
        rn = np.zeros((self.N, 2))
        rR = np.ones(self.N)
        rw = np.zeros(self.N)
        rk = np.full(self.N, -1)
        nr = len(rs)
        if nr:
            inside = (np.abs(s[None, :] - rs[:, None]) < (rh + 5e-4)[:, None]).any(0)
            w[inside] = 0.0
        if nr and mj:
            pm = ev["pm"][:mj]
            along = ((rcen[:, None, :] - pm[None, :, :]) * tdir[None, :, :]).sum(2) / self.L
            selm = (along >= -1e-9) & (along <= 1.0 + 1e-9)
            seg = np.nonzero(selm.any(0))[0]
            if len(seg):
                k = nr - 1 - np.argmax(selm[::-1, seg], axis=0)
                rt[seg] = np.clip(along[k, seg], 0.0, 1.0)
                rc[seg] = rcen[k]
                rn[seg] = rnrm[k]
                rR[seg] = rrad[k]
                rw[seg] = 1.0
                rk[seg] = k
        if nr and mj:
            # a ring that no segment took, e.g. in the gap between two rolling caps (the
            # joint gap 2 r (1 - cos(q/2)) is 0.35 mm at 10 deg, 0.79 mm at 15 deg) or
            # just ahead of the tip: the nearest free segment end within RING_GAP_REACH
            # takes it, else no segment would feel it and the body passes through
            # (before: the assignment flipped between "segment 6 takes the middle ring"
            # and "no segment does" on S-Sharp until the re-assignments ran out)
            for q in range(nr):
                if (rk[:mj] == q).any():
                    continue
                out = np.where(along[q] > 1.0, along[q] - 1.0, -along[q])
                cand = (rk[:mj] < 0) & (out <= RING_GAP_REACH / self.L)
                if cand.any():
                    i = int(np.argmin(np.where(cand, out, np.inf)))
                    rt[i] = 0.0 if along[q, i] < 0.0 else 1.0
                    rc[i] = rcen[q]
                    rn[i] = rnrm[q]
                    rR[i] = rrad[q]
                    rw[i] = 1.0
                    rk[i] = q
        P[sl["ring_t"]] = rt
        P[sl["ring_c"]] = rc.ravel()
        P[sl["ring_n"]] = rn.ravel()
        P[sl["ring_R"]] = rR
        P[sl["ring_w"]] = rw
        self._ring_of = rk
        P[sl["samp_a"]] = env.pts[idx].ravel()
        P[sl["samp_n"]] = env.nrm[idx].ravel()
        P[sl["samp_R"]] = env.rad[idx] + self.tube_extra
        P[sl["samp_w"]] = w
        self._last_s = s
        self._last_X = X
        return idx, s

    def _warm(self, mj):
        """Warm start (nz,): the last angles of the deployed body joints (chain order) and
        the last tensions."""
        z = np.zeros(self.model.nz)
        if mj:
            get = self.z_by_body.get
            z[:mj] = [get(b, 0.0) for b in range(mj - 1, -1, -1)]
        z[self.N:] = self.T
        return z

    # ------------------------------------------------------------------ a state
    def solve_state(self, kind, duration):
        P, mj, u = self._params(None)
        z = self._warm(mj)
        if mj == 0:
            self._record(kind, duration, P, z, mj, 0.0)
            return
        res = 0.0
        idx_prev, _s = self._assign(P, z, mj)
        if self.wall_friction:
            P[self.sl["samp_F"]] = self._wall_friction_loads(P, mj)
        for it in range(_ASSIGN_ROUNDS):
            z, res, ev, moved = self._solve(z, P, mj)
            if self.wall_friction and it == 0:
                # one fixed-point update of the lagged friction with the new contacts
                self._keep_contacts(ev, mj, copy=False)
                P[self.sl["samp_F"]] = self._wall_friction_loads(P, mj)
                z, res, ev, moved = self._solve(z, P, mj)
            # keep the assignment if no sample moved by more than 1 mm in the solve
            if moved < 1e-3:
                self._ev_cache = (z, ev)
                break
            P2 = P.copy()
            ring_of, last_s, last_X = self._ring_of, self._last_s, self._last_X
            idx, _s = self._assign(P2, z, mj, ev)
            moved = np.abs(self.env.s[idx] - self.env.s[idx_prev])
            if np.all(moved < 1.5e-3) and np.array_equal(ring_of, self._ring_of):
                # the solve's assignment stands (``ev`` is the report at (z, P))
                self._ring_of, self._last_s, self._last_X = ring_of, last_s, last_X
                self._ev_cache = (z, ev)
                break
            P = P2
            idx_prev = idx
        else:
            # the assignment did not settle in _ASSIGN_ROUNDS rounds: solve once more with
            # the last one, so the state is an equilibrium of the parameters it is recorded
            # with (before, it was recorded at the previous solve's angles under a newer,
            # never-solved assignment: a 16 N spike on C-Gentle tendon-only at 24 sub-steps)
            z, res, ev, moved = self._solve(z, P, mj)
            self._ev_cache = (z, ev)
            self.unsettled += 1
        self.max_residual = max(self.max_residual, res)
        if res > 1e-6:
            self.unconverged += 1
        self.z_by_body.update(zip(range(mj - 1, -1, -1), z[:mj].tolist(), strict=True))
        self.T = np.array(z[self.N:], float)
        self._record(kind, duration, P, z, mj, res)

    def _record(self, kind, duration, P, z, mj, res):
        """Append the :class:`StateRecord` of the solved state (z, P) (see its fields)."""
        cache, self._ev_cache = self._ev_cache, None
        if cache is not None and cache[0] is z:
            ev = cache[1]
        else:
            ev = self.model.evaluate(z, P, reference=self.reference)
        if self.mode == "tdcr" or self.params.mu_wall > 0:
            # ev's arrays are its own (reports are fresh copies): views are safe to keep
            self._keep_contacts(ev, mj, copy=False)
        nr, N, S, rsc, rhc, rix, ph_s = self._record_consts()
        ring_force = np.zeros((nr, N))
        passing = np.zeros((nr, N), bool)
        stub_pole = self._stub_pole(P)
        if mj:
            pts = np.empty((mj + 1, 2))
            pts[0] = stub_pole
            pts[1:] = ev["pp"][:mj]
            # route arc length of the samples from the assignment the solve used (the body
            # moves laterally by < 1 mm in a solve)
            s_samp = self._last_s[: mj * S].reshape(mj, S)
            samp = np.concatenate([ev["samp_f"].ravel()[: mj * S], ev["ring_f"].ravel()[:mj]])
            rf = samp[mj * S:]
            if nr:
                # body segment b = mj - 1 - i (head = 0): reverse the chain order
                mine = self._ring_of[mj - 1::-1] == rix
                ring_force[:, :mj] = np.where(mine, rf[::-1], 0.0)
                passing[:, :mj] = ((s_samp[::-1, 0] - rhc <= rsc)
                                   & (rsc <= s_samp[::-1, -1] + rhc))
            wall = float(samp.sum())
            peak = float(samp.max(initial=0.0))
            tip_s = float(s_samp[-1, -1])
        else:
            pts = stub_pole[None, :]
            wall = peak = 0.0
            tip_s = float(self.env.project_s(stub_pole)[0])
        phase = 1
        for t in ph_s:
            if tip_s >= t:
                phase += 1
        rects = None
        if self.record_rects:
            rects = self._rects(ev, mj, stub_pole, P)
        self.records.append(StateRecord(
            kind, self.cycle_index, self.ell, tip_s, phase, float(duration),
            z[:mj].astype(float), pts, ring_force, passing, wall, peak,
            float(z[self.N:].max()) if mj else 0.0, float(res), rects))

    def _record_consts(self):
        """Per-simulator constants of :meth:`_record` (built once): number of rings,
        of robot segments, of samples per segment, ring arc lengths (nr, 1) m, half
        thicknesses (nr, 1) m, ring indices (nr, 1), and the tip arc lengths (m) from
        which the phases 2.. start (the entry ring of every ring after the first)."""
        rc = self.__dict__.get("_rc")
        if rc is None:
            rs, rh = self._ring_arrays()[:2]
            nr = len(self.rings)
            rc = self._rc = (nr, self.spec.segment_count, len(SAMPLE_T), rs[:, None],
                             rh[:, None], np.arange(nr)[:, None],
                             tuple(r.s - 0.5 * r.thickness for r in self.rings[1:]))
        return rc

    def _keep_contacts(self, ev, mj, copy):
        """Remember the sample contact forces (N) and headings (rad) of the deployed body
        segments of report ``ev`` (body segment id b = mj - 1 - i) for the lagged wall
        friction; ``copy``: own arrays (else views of ``ev``)."""
        S = len(SAMPLE_T)
        sf = ev["samp_f"].ravel()[: mj * S].reshape(mj, S)
        if copy:
            sf = sf.copy()
        ids = range(mj - 1, -1, -1)
        phis = ev["phi"][:mj, 0].tolist()
        self.fn_by_body.update(zip(ids, sf, strict=True))
        self.phi_by_body.update(zip(ids, phis, strict=True))
        # the same rows in chain order: the wall friction of a state with the same m_j
        # reads exactly these (both dicts are written only here)
        self._kc_last = (mj, sf, phis)

    def _stub_pole(self, P):
        """Distal pole (2,) m of the entry stub for parameters ``P``."""
        st = getattr(self, "_stub", None)
        if st is None:
            e = self.env.entry
            st = self._stub = (np.array([e[0], e[1]]), np.array(
                [math.cos(e[2]), math.sin(e[2])]), self.sl["s_first"].start)
        return st[0] + P[st[2]] * st[1]

    def _rects(self, ev, mj, stub_pole, P):
        """Body rectangles (k, 4) rows (x, y, heading, length) m, rad of the state for
        lambda_FTL: the entry stub (if any), then the deployed segments."""
        e = self.env.entry
        s_first = float(P[self.sl["s_first"]][0])
        stub = s_first > 1e-9
        out = np.empty((mj + int(stub), 4))
        if stub:
            out[0] = (e[0], e[1], e[2], s_first)
        seg = out[int(stub):]
        seg[:, :2] = ev["pm"][:mj]
        seg[:, 2] = ev["phi"][:mj, 0]
        seg[:, 3] = self.L
        return out

    # ------------------------------------------------------------------ friction loads
    def _friction_loads(self, sliders, direction):
        """:meth:`_friction_loads_loop` (the definition; the reference path uses it),
        on the fast path computed for all ``sliders`` at once
        (:meth:`_friction_loads_vec`: the same operations; speed, issue 4)."""
        if self.reference:
            return self._friction_loads_loop(sliders, direction)
        return self._friction_loads_vec(sliders, direction)

    def _fric_consts(self):
        """Per-channel constants of :func:`fjm_friction_mean` (built once): channel
        azimuths (n_fjm, 1) rad, ``phi`` of eq. (1) (n_fjm, 1) rad, ``cos(psi) /
        cos(phi)`` (n_fjm, 1), the passage length at 10 deg (n_fjm, 1) m, the cap
        diameter m, the entry heading rad and its (cos, sin), and per FJM index the
        lever of its channel -rho cos(azimuth) m."""
        fc = getattr(self, "_fc", None)
        if fc is None:
            spec = self.spec
            azs = np.asarray(spec.fjm_azimuths, float).reshape(-1, 1)
            psi = spec.fjm_polar
            phi = np.arctan(np.tan(psi) * np.cos(azs))
            e2 = self.env.entry[2]
            rho = spec.fjm_radial
            fc = self._fc = (azs, phi, np.cos(psi) / np.cos(phi),
                             fjm_passage(_GENTLE, azs, psi, spec.cap_radius),
                             2 * spec.cap_radius, e2, (math.cos(e2), math.sin(e2)),
                             {f.index: -(rho * math.cos(f.azimuth)) for f in self.fjms})
        return fc

    def _fric_mean(self, bend):
        """:func:`fjm_friction_mean` for bends (m,) rad, with the per-channel constants of
        :meth:`_fric_consts` (the same operations in the same order, bit-identical)."""
        azs, phi, ratio, l10, dcap = self._fric_consts()[:5]
        pr = self.params
        if not (bend > _GENTLE).any():
            # no joint beyond 10 deg: theta' = 10 deg exactly, so every channel's excess
            # passage is exactly 0 and its row is base + per_rad bend; the rows summed
            # in channel order as fr.sum(0) does
            x = pr.fjm_friction_base + pr.fjm_friction_per_rad * bend
            acc = x
            for _ in range(len(azs) - 1):
                acc = acc + x
            return acc / len(azs)
        b = bend[None, :]
        over = _GENTLE + smooth_pos(b - _GENTLE, 1e-3)
        lb = dcap * (1 - ratio * np.cos(phi - over / 2))
        excess = np.maximum(lb - l10, 0.0)
        fr = (pr.fjm_friction_base + pr.fjm_friction_per_rad * b
              + pr.fjm_offset_friction * excess)
        return fr.sum(0) / len(azs)

    def _friction_loads_vec(self, sliders, direction):
        """:meth:`_friction_loads_loop` on (n_sliders, m_j) arrays, the sliders' loads
        added in their order.  Keep in step with the loop version:
        tests/test_mechanics_numerics.py compares the two."""
        mj, frac, u = self._joint_world()
        F = np.zeros((self.N, 2))
        mom = np.zeros(self.N)
        if mj == 0 or not sliders:
            return F, mom
        get = self.z_by_body.get
        q = np.array([get(b, 0.0) for b in range(mj - 1, -1, -1)], float)
        e2, cs2, lever = self._fric_consts()[5:]
        phi = e2 + np.cumsum(q)     # rolling caps add no rotation
        # rows: the entry direction, then the heading of every chain segment
        tt = np.empty((mj + 1, 2))
        tt[0] = cs2
        tt[1:, 0] = np.cos(phi)
        tt[1:, 1] = np.sin(phi)
        tdir, tprev = tt[1:], tt[:-1]
        fric = self._fric_mean(np.abs(q))
        fj, riding = self.fjms, self.riding
        depth = np.array([self.ell if fi in riding else fj[fi - 1].depth for fi in sliders],
                         float)
        span = np.minimum(np.maximum(depth[:, None] - u[None, :], 0.0), 1.0)
        mag = span * fric
        s_dist = -direction * (np.cumsum(mag[:, ::-1], axis=1)[:, ::-1] - mag)
        s_prox = s_dist - direction * mag
        add = s_dist[:, :, None] * tdir[None] - s_prox[:, :, None] * tprev[None]
        cm = np.array([lever[fi] * direction for fi in sliders])
        dm = cm[:, None] * mag
        Fm, mm = F[:mj], mom[:mj]
        for k in range(len(sliders)):
            Fm += add[k]
            mm += dm[k]
        return F, mom

    def _friction_loads_loop(self, sliders, direction):
        """Dead loads (F (N,2) at the joint contact points, couple (N,)) on the body of the
        FJMs ``sliders`` (index list) sliding through the joints they span: direction +1 an
        FJM pushed forward by its motor (extension), -1 the jammed rails retracted by their
        motors while the body advances (docs/mechanics.md, "Friction of the FJMs").

        Each FJM is a string through its channel: the friction ``m_i`` it meets at joint i
        adds to its axial force proximally, ``S_{i-1} = S_i - direction m_i`` (tension > 0),
        ``S = 0`` beyond its tip; on the body it acts at joint i with ``S_i u_i - S_{i-1}
        u_{i-1}`` (u_i the heading of chain segment i, u_{-1} the entry): the friction along
        the body plus the FJM's push on the channel at the bend (a compressed FJM pushes
        outwards, a tensioned rail inwards).  The loads of one FJM sum to its axial force at
        the entry (taken by the base) and put no moment on any joint except the couple of
        the channel's lever ``y_f = rho cos(azimuth)``: a force pair inside the body (a
        tendon in a tube) does not bend it."""
        mj, frac, u = self._joint_world()
        F = np.zeros((self.N, 2))
        mom = np.zeros(self.N)
        if mj == 0 or not sliders:
            return F, mom
        z = self._warm(mj)
        q = z[:mj]
        phi = self.env.entry[2] + np.cumsum(q)     # rolling caps add no rotation
        tdir = np.stack([np.cos(phi), np.sin(phi)], 1)
        tprev = np.vstack([[math.cos(self.env.entry[2]), math.sin(self.env.entry[2])],
                           tdir[:-1]])
        bend = np.abs(q)
        rho = self.spec.fjm_radial
        # one friction per joint passage for every FJM: the mean over the four channels
        # (side-independent, docs/mechanics.md "Friction of the FJMs")
        fric = fjm_friction_mean(self.spec, self.params, bend)
        for fi in sliders:
            f = self.fjms[fi - 1]
            depth = self.ell if fi in self.riding else f.depth
            span = np.minimum(np.maximum(depth - u, 0.0), 1.0)
            mag = span * fric
            y = rho * math.cos(f.azimuth)
            # axial force (tension > 0) distal (S_i) and proximal (S_{i-1}) of each joint
            s_dist = -direction * (np.cumsum(mag[::-1])[::-1] - mag)
            s_prox = s_dist - direction * mag
            F[:mj] += s_dist[:, None] * tdir - s_prox[:, None] * tprev
            mom[:mj] += -y * direction * mag
        return F, mom

    # ------------------------------------------------------------------ the cycle
    def run(self):
        p = self.params
        nsub = max(1, int(p.substeps_per_segment))
        self.solve_state("start", 0.0)
        for ci, cyc in enumerate(self.cycles):
            self.cycle_index = ci
            k = int(cyc.segments)
            m0 = int(round(self.ell))
            target = self._cycle_target(cyc, m0, k)
            if self.mode == "tdcr":
                self._advance(k, nsub, sliders=())
                self._steer(target, k)
                continue
            order = list(cyc.fjm_order)
            first, rest = order[0], order[1:]
            # step 1: release the first FJM; it rides along with the body
            fa = self.fjms[first - 1]
            fa.jammed = False
            self.riding.add(first)
            self.solve_state("release", p.switch_time)
            # step 2: advance, jammed FJMs are rails
            rails = [f.index for f in self.fjms if f.jammed]
            self._advance(k, nsub, sliders=rails)
            # step 3: steer
            self._steer(target, k)
            # step 4: jam the first FJM (records its rest shape)
            self._jam(fa, ci)
            self.solve_state("jam", p.switch_time)
            self.tendon_held[:] = 0.0
            self.T = np.zeros(2)
            self.solve_state("slack", p.steer_time)
            # steps 5-8: the other FJMs
            for fi in rest:
                f = self.fjms[fi - 1]
                f.jammed = False
                d0 = f.depth
                dist = self.ell - d0
                if dist <= 1e-9:
                    self.solve_state("release", p.switch_time)
                else:
                    # release and extension are one state each sub-step (the release alone
                    # only softens one of four FJMs; its 2 s are added to the first sub-step)
                    # the body does not move while an FJM is extended: one state with the
                    # friction of the whole passage (its span grows to the new depth)
                    steps = max(1, int(math.ceil(self.params.extend_substeps * dist - 1e-9)))
                    for s in range(steps):
                        self.loads = self._friction_loads([fi], +1.0)
                        f.depth = d0 + dist * (s + 1) / steps
                        self.solve_state("extend", dist * self.L / steps / p.fjm_speed
                                         + (p.switch_time if s == 0 else 0.0))
                    self.loads = None
                # the jam freezes the shape the body has once the extension has stopped:
                # the kinetic friction and the axial force it built are gone (the jammed
                # FJMs spring back elastically), so the jam state is solved first and the
                # FJM records that shape (docs/mechanics.md, "The cycle", step 6)
                self.solve_state("jam", p.switch_time)
                self._jam(f, ci)
        return self.records

    def _cycle_target(self, cyc, m0, k):
        """Signed tendon target (rad) of the k head joints of this cycle."""
        del m0, k
        return float(cyc.bend) * math.cos(float(cyc.direction))

    def _advance(self, k, nsub, sliders):
        steps = k * nsub
        ell0 = self.ell
        for s in range(steps):
            if sliders:
                self.loads = self._friction_loads(list(sliders), -1.0)
            self.ell = min(ell0 + k * (s + 1) / steps, float(self.N))
            self.wall_friction = True
            self.solve_state("advance", k * self.L / steps / self.params.base_speed)
            self.wall_friction = False
        self.loads = None
        self.ell = float(round(self.ell))

    def _wall_friction_loads(self, P, mj):
        """Coulomb friction of the advancing body on the walls (dead loads at the samples,
        from the last contact forces of the same body segments): ``-mu f_n t``.  Returns
        (N S 2,) N, sample-major (x, y); zero for body segments without contact forces
        yet."""
        S = len(SAMPLE_T)
        F = np.zeros((self.N * S, 2))
        mu = self.params.mu_wall
        if mu <= 0 or not mj:
            return F.ravel()
        last = self.__dict__.get("_kc_last")
        if last is not None and last[0] == mj:
            # every body segment's entries are the last _keep_contacts' rows
            fm, ph, have = last[1], last[2], None
        else:
            gf, gp = self.fn_by_body.get, self.phi_by_body.get
            ids = range(mj - 1, -1, -1)
            fs = [gf(b) for b in ids]
            have = [f is not None for f in fs]
            if not any(have):
                return F.ravel()
            zero = np.zeros(S)
            fm = np.array([f if h else zero for f, h in zip(fs, have, strict=True)], float)
            ph = [gp(b, 0.0) for b in ids]
        t = np.array([[math.cos(p), math.sin(p)] for p in ph], float)
        Fv = F[: mj * S].reshape(mj, S, 2)
        Fv[:] = (-mu * fm)[:, :, None] * t[:, None, :]
        if have is not None and not all(have):
            Fv[~np.array(have)] = 0.0
        return F.ravel()

    def tendon_passage(self, q, sigma):
        """In-plane passage length (m) of the left (sigma = +1) or right (-1) tendon at
        joint bends q (rad), eq. (1) with psi = alpha and twist 0 / pi."""
        r, a = self.spec.cap_radius, self.spec.tendon_polar
        return 2 * r * (1 - np.cos(a - sigma * np.asarray(q, float) / 2))

    def _pull_for(self, q, sigma):
        """m the motor must draw tendon ``sigma`` in for its passage at bends q (rad) to
        be just taut (eq. 1 summed over the deployed joints)."""
        l0 = self.tendon_passage(0.0, sigma)
        return -float(np.sum(self.params.tendon_coupling * (self.tendon_passage(q, sigma)
                                                            - l0)))

    def _steer(self, target, k):
        """Steer the k head joints towards ``(1 - steer_error) * target`` (signed rad).

        The tendon of the bend side is drawn in by the eq. (1) length change that takes
        the head joints from their current angles to the command, from the tendon just
        taut at the current shape (Sec. IV, "precise length adjustments for both tendons
        ... based on the steering angle and joint dimensions"; Sec. III: "the tendon
        stepper motors are controlled to bend the head segment"); the other tendon is
        loose.  The achieved bends follow from the equilibrium (docs/mechanics.md,
        "tendon drive"): in FJM mode the jammed rails keep the rest of the body, in
        tendon-only mode the whole soft body shares the pull.  A straight head needs no
        new pull: in FJM mode both tendons stay loose, in tendon-only mode the held
        tendon stays as it is (the motor keeps its length, Sec. V-B TDCR)."""
        e = self.params.steer_error
        mj, _frac, _u = self._joint_world()
        if abs(target) <= 1e-12:
            if self.mode == "fjm":
                self.tendon_held[:] = 0.0
            self.solve_state("steer", self.params.steer_time)
            return
        cmd = (1.0 - e) * target
        kk = min(k, mj)
        sigma = 1.0 if target >= 0 else -1.0
        side = 0 if sigma > 0 else 1
        z = self._warm(mj)
        qa = z[:mj].copy()
        if kk:
            qa[mj - kk:] = cmd
        self.tendon_pull = np.zeros(2)
        self.tendon_pull[side] = self._pull_for(qa, sigma)
        if self.tendon_held[side] == 0.0:
            self.T = np.zeros(2)
        self.tendon_held[:] = 0.0
        self.tendon_held[side] = 1.0
        if kk and self.mode == "fjm":
            self._servo_pull(side, cmd, kk)
        self.solve_state("steer", self.params.steer_time)

    def _servo_pull(self, side, cmd, kk, tol=_SERVO_TOL, max_iter=16):
        """Adjust the pull of tendon ``side`` so that the mean of the ``kk`` head joints
        reaches ``cmd`` (rad) in equilibrium, the tension capped at
        ``params.tendon_max_tension`` (docs/mechanics.md, "tendon drive").

        Root of ``h(pull) = max(T / T_max - 1, s (head - cmd) / |cmd|)`` (s = sign of
        the command; h grows with the pull): Newton steps from the model's Jacobian at the
        solution (implicit function theorem, one linear solve), kept inside the bracket
        of the pulls seen so far, bisection when a step leaves it or after 6 steps (a
        contact that switches makes h jump).  Unconverged after ``max_iter`` solves, the
        pull is the bracket's lower end (tension below the cap)."""
        n = self.N
        tmax = float(self.params.tendon_max_tension)
        sgn = 1.0 if cmd >= 0 else -1.0
        scale = max(abs(cmd), 1e-3)
        lo = hi = None                      # (pull, h) with h < 0, h > 0
        for it in range(max_iter):
            P, mj, _u = self._params(None)
            z = self._warm(mj)
            self._assign(P, z, mj)
            z, _res = self.model.solve(z, P, reference=self.reference)
            self.z_by_body.update(zip(range(mj - 1, -1, -1), z[:mj].tolist(), strict=True))
            self.T = np.array(z[n:], float)
            head = float(z[mj - kk:mj].sum() / kk)      # np.mean's sum and quotient
            T = float(z[n + side])
            h_cap, h_ang = T / tmax - 1.0, sgn * (head - cmd) / scale
            h = max(h_cap, h_ang)
            pull = float(self.tendon_pull[side])
            if abs(h) <= (tol / scale if h_ang >= h_cap else _SERVO_CAP_TOL):
                return
            if T <= 1e-9 and h_ang > 0:
                # the head is already past the command with the tendon slack (walls bend
                # it): a tendon cannot push, nothing to servo
                return
            if h < 0:
                lo = (pull, h) if lo is None or pull > lo[0] else lo
            else:
                hi = (pull, h) if hi is None or pull < hi[0] else hi
            num = self.model._numeric()
            _r, J = (num.resjac_vm if self.reference else num.resjac)(z, P)
            rhs = np.zeros(self.model.nz)
            # d(residual)/d(pull_side): only the drive equation, -kt sp'(stretch + pull)
            rhs[n + side] = 1.0
            try:
                dz = np.linalg.solve(J, rhs)     # dz per unit of (kt sp') d pull
            except np.linalg.LinAlgError:
                dz = np.zeros(self.model.nz)
            if h_ang >= h_cap:
                dh = sgn * float(dz[mj - kk:mj].sum() / kk) / scale
            else:
                dh = float(dz[n + side]) / tmax
            kt = self.params.k_tendon
            new = pull - h / dh / kt if abs(dh) > 1e-15 and T > 1e-9 else None
            if lo is not None and hi is not None:
                if new is None or not lo[0] < new < hi[0] or it >= 6:
                    new = 0.5 * (lo[0] + hi[0])
            elif new is None:
                new = pull + (1e-5 if h < 0 else -1e-5)
            self.tendon_pull[side] = new
        # not converged in max_iter solves: keep the lower end of the bracket (reported in
        # Prediction.diagnostics["servo_unconverged"]; the steer state is still solved)
        self.servo_unconverged += 1
        if lo is not None:
            self.tendon_pull[side] = lo[0]

    def _jam(self, f, ci):
        mj, frac, u = self._joint_world()
        z = self._warm(mj)
        rest = np.zeros(self.n_path + 1)
        for i in range(mj):
            j = int(round(u[i]))
            if 0 <= j <= self.n_path:
                rest[j] = z[i]
        f.rest = rest
        f.depth = self.ell
        f.jammed = True
        self.riding.discard(f.index)
        f.history.append((ci, f.depth, rest[:mj].copy()))
