"""CasADi-facing wall-force terms for the optimiser (exact derivatives, no callbacks).

The same :class:`~planner.mechanics.chain.ChainModel` graph the simulator evaluates
numerically is solved here symbolically with a CasADi Newton ``rootfinder``, whose
derivatives w.r.t. the parameters follow from the implicit-function theorem.

Model of one *stage* (deployed length m joints, after the cycle that deployed joint
m-1 has jammed all FJMs): FJM mode -- every FJM spans the m joints, jammed at the
planned bends scaled by the steering error, ``Q_i = (1 - e) b_i``, stiffness
``k_body + n_fjm k_jammed``; the last FJM extension pushes friction through every
joint (eq. (1) offset term above 10 deg, docs/mechanics.md) as dead loads; walls and
checkpoint rims as in the simulator, with pieces assigned from a numeric reference
path (re-assign between NLP solves with ``ForceTerms.assign``).  Tendon-only mode --
vented FJMs (rest straight), the head joint steered to its planned bend by the
length-controlled tendon of its side (docs/mechanics.md, "tendon drive").

Agreement with the simulator (measured, ``jsnake bench plan``, "Force-model agreement"):
this reduced model is NOT what the plan is judged by.  About the reference bends of the
2D channels its peak is a median 0-116 % of ``simulate``'s (0-538 % point to point,
mechanics model M3 as refitted; before M3: s_sharp 110 vs 518 mN) and it ranks cycle
partitions differently (Spearman 0.00-0.87; before M3 it gave [1]*12 and [2, 4, 4, 2] the same
force, the simulation 518 vs 10347 mN on s_sharp), because the simulated peak is carried by states
this stage model leaves out: the advance sub-steps (rest angles interpolated between world
joints while the body slides along the rails), the jammed shape set by the steer's
under-bend and the slack spring-back, and the extension friction of vented FJMs.  The
optimiser therefore minimises the simulation itself (``planner.optimize.SimulatedForceModel``)
and keeps this model as ``--force-model core`` (fast, exact derivatives).

Usage (O)::

    b = ca.MX.sym("b", n)                      # per-slot signed bends, rad
    ft = casadi_force_terms(problem, b, mode="fjm")
    ft.assign(b_ref)                           # numeric (n,), before building the NLP
    J = ft.peak                                # MX, N: smooth max wall force
    # ft.stage_peak (n_stages,), ft.mean, ft.friction are MX too; ft.parameters is the
    # MX symbol of the numeric assignment, pass ft.parameter_values as its value
    # (nlpsol 'p'), or use ft.function(): Function(b, p) -> [peak, stage_peak, mean].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .chain import SAMPLE_T
from .env import Env
from .ftl import get_model
from .params import MechanicsParams, load_params

_GENTLE = math.radians(10.0)


def _passage(bend, twist, psi, radius):
    """Eq. (1) on CasADi expressions (bend >= 0, rad)."""
    phi = math.atan(math.tan(psi) * math.cos(twist))
    return 2 * radius * (1 - math.cos(psi) / math.cos(phi) * ca.cos(phi - bend / 2))


def _sabs(x, eps=1e-4):
    return ca.sqrt(x * x + eps * eps) - eps


def _pnorm(f, p, eps):
    """Smooth max of non-negative forces: (sum f^p + eps^p)^(1/p) - eps (N); equals the
    max for a single contact, 0 for none, never below the max."""
    return (ca.sum1(f ** p) + eps ** p) ** (1.0 / p) - eps


def _sp(x, eps):
    return 0.5 * (x + ca.sqrt(x * x + eps * eps))


@dataclass
class ForceTerms:
    """Symbolic wall-force terms (see module docstring).  All forces in N."""

    peak: ca.MX
    stage_peak: ca.MX
    mean: ca.MX
    friction: ca.MX
    bends: ca.MX
    parameters: ca.MX
    parameter_values: np.ndarray
    _assign_fn: object

    def assign(self, bends_value) -> np.ndarray:
        """Re-assign wall pieces and rims from numeric bends (n,) rad; returns (and stores)
        the new ``parameter_values``."""
        self.parameter_values = self._assign_fn(np.asarray(bends_value, float))
        return self.parameter_values

    def function(self) -> ca.Function:
        """``Function("wall_force", [b, p], [peak, stage_peak, mean, friction])``."""
        return ca.Function("wall_force", [self.bends, self.parameters],
                           [self.peak, self.stage_peak, self.mean, self.friction])


def casadi_force_terms(problem, signed_bends, mode: str = "fjm",
                       params: MechanicsParams | None = None, stages=None, *,
                       env: Env | None = None, spec=None, temperature: float = 0.005,
                       bends_ref=None) -> ForceTerms:
    """Smooth predicted wall force as CasADi MX of the per-slot signed bends.

    Parameters
    ----------
    problem : Problem (2D) or None with ``env`` and ``spec``.
    signed_bends : MX (n, 1), rad.
    mode : "fjm" | "tdcr".
    stages : iterable of deployed joint counts (default 1..n).
    temperature : N, smoothing of the max (a 4-norm with this offset, 5 mN).
    bends_ref : numeric (n,) bends for the initial assignment (default: the problem's
        reference bends, else zeros).
    """
    params = params or load_params()
    spec = spec or problem.robot
    env = env or Env.from_problem(problem)
    b = signed_bends
    n = int(b.shape[0])
    N = min(n, spec.segment_count)
    model = get_model(spec, N, 2 * len(env.rings), params)
    sl = model.sl
    stages = list(stages) if stages is not None else list(range(1, N + 1))
    S = len(SAMPLE_T)
    per_stage = S * N * 6 + N * 7
    n_assign = len(stages) * per_stage
    Pa = ca.MX.sym("wall_assignment", n_assign)
    e = params.steer_error
    nf = spec.fjm_count
    base = model.empty_params()
    base[sl["base"]] = list(env.entry)
    base[sl["weight"]] = params.segment_mass * env.gravity
    rho_m = spec.fjm_radial
    stage_peaks, means, frics = [], [], []
    off = 0
    for m in stages:
        on = np.zeros(N)
        on[:m] = 1.0
        onDM = ca.DM(on)
        if mode == "fjm":
            kj = params.k_jammed
            Kv = params.k_body + nf * kj
            K = ca.DM(np.where(on > 0, Kv, 1.0))
            Q = ca.vertcat(*[(nf * kj * (1 - e) * b[i] / Kv) if i < m else 0 for i in range(N)])
        else:
            Kv = params.k_body + nf * params.k_released
            K = ca.DM(np.where(on > 0, Kv, 1.0))
            Q = ca.DM.zeros(N)
        # heading of each segment along the plan, for the friction dead-load directions
        phi = env.entry[2] + ca.cumsum(b[:N])
        Fx, Fy, mom, ftot = [], [], [], 0
        for i in range(N):
            if i < m and mode == "fjm":
                bend = _sabs(b[i])
                fr = 0
                mi = 0
                for az in spec.fjm_azimuths:
                    # the last FJM extension of the stage: friction through every joint
                    # (twist 0 for the inner side of a left bend; smooth in b via cos)
                    over = _GENTLE + _sp(bend - _GENTLE, 1e-3)
                    lb = _passage(over, az, spec.fjm_polar, spec.cap_radius)
                    l10 = _passage(_GENTLE, az, spec.fjm_polar, spec.cap_radius)
                    f = (params.fjm_friction_base + params.fjm_friction_per_rad * bend
                         + params.fjm_offset_friction * (lb - l10))
                    fr = fr + f / nf
                    mi = mi - rho_m * math.cos(az) * f / nf
                Fx.append(fr * ca.cos(phi[i]))
                Fy.append(fr * ca.sin(phi[i]))
                mom.append(mi)
                ftot = ftot + fr
            else:
                Fx.append(0)
                Fy.append(0)
                mom.append(0)
        loadF = ca.vec(ca.horzcat(ca.vertcat(*Fx), ca.vertcat(*Fy)).T)
        tc = ca.DM(np.where(on > 0, params.tendon_coupling, 0.0))
        if mode == "tdcr":
            # as in the FTL simulator: the tendon of the head's bend side held at the
            # eq. (1) length of the body at its (steer-error-scaled) planned shape, head
            # included (taut at the shape before the steer plus the head's change)
            r_c, a_t = spec.cap_radius, spec.tendon_polar
            l0 = 2 * r_c * (1 - math.cos(a_t))
            qc = ca.vertcat(*[(1 - e) * b[i] for i in range(m)])
            c_t = params.tendon_coupling
            pull = ca.vertcat(-c_t * ca.sum1(2 * r_c * (1 - ca.cos(a_t - qc / 2)) - l0),
                              -c_t * ca.sum1(2 * r_c * (1 - ca.cos(a_t + qc / 2)) - l0))
            steer = ca.vertcat(ca.if_else(b[m - 1] > 0, 1, 0), ca.if_else(b[m - 1] < 0, 1, 0))
        else:
            pull = ca.DM.zeros(2)
            steer = ca.DM.zeros(2)
        na = S * N * 6
        samp = Pa[off: off + na]
        ring = Pa[off + na: off + per_stage]
        off += per_stage
        parts = {
            "K": K, "Q": Q, "tc": tc, "steer": steer,
            "pull": pull, "kt": params.k_tendon, "teps": TENDON_SMOOTHING,
            "base": ca.DM(base[sl["base"]]),
            "s_first": 0.0, "seg_on": onDM,
            "samp_a": samp[0: 2 * S * N], "samp_n": samp[2 * S * N: 4 * S * N],
            "samp_R": samp[4 * S * N: 5 * S * N], "samp_w": samp[5 * S * N: 6 * S * N],
            "samp_F": ca.DM.zeros(2 * S * N),
            "ring_t": ring[0:N], "ring_c": ring[N:3 * N], "ring_n": ring[3 * N:5 * N],
            "ring_R": ring[5 * N:6 * N], "ring_w": ring[6 * N:7 * N],
            "load_F": loadF, "load_m": ca.vertcat(*mom),
            "weight": ca.DM(base[sl["weight"]]),
        }
        # slices the surrogate does not model (the simulator's rail-tip dead band, M3):
        # zero, i.e. absent
        for name, size in model.layout.sizes():
            parts.setdefault(name, ca.DM.zeros(size))
        pvec = ca.vertcat(*[ca.MX(parts[name]) if not isinstance(parts[name], ca.MX)
                            else parts[name] for name, _size in model.layout.sizes()])
        rf = _rootfinder(model)
        z0 = ca.vertcat(Q * 0 + ca.vertcat(*[b[i] if i < m else 0 for i in range(N)]), 0, 0)
        z = rf(z0, pvec)
        rep = model.report(z, pvec)
        out = dict(zip(model.report_names, rep, strict=True))
        forces = ca.vertcat(out["samp_f"], out["ring_f"])
        stage_peaks.append(_pnorm(forces, 4, temperature))
        means.append(ca.sum1(forces) / max(m, 1))
        frics.append(ftot)
    sp_vec = ca.vertcat(*stage_peaks)
    peak = _pnorm(sp_vec, 4, temperature)
    mean = ca.sum1(ca.vertcat(*means)) / len(stages)
    fric = ca.sum1(ca.vertcat(*frics))

    extra = params.paper_rig_clearance if getattr(problem, "paper", None) else 0.0

    def assign_fn(bv):
        return _assign_values(model, env, spec, stages, bv, extra)

    if bends_ref is None:
        try:
            bends_ref = np.asarray(problem.reference_bends(), float).ravel()[:n]
        except Exception:  # noqa: BLE001 - no reference: straight
            bends_ref = np.zeros(n)
    pv = assign_fn(np.asarray(bends_ref, float))
    return ForceTerms(peak, sp_vec, mean, fric, b, Pa, pv, assign_fn)


_RF_CACHE: dict = {}

#: m, smoothing of the tendon's positive part in the surrogate (the simulator uses 1e-5 m):
#: the TDCR stage equilibria sit near the held tendon's slack/taut kink, where a sharp
#: kink makes the force's derivative w.r.t. the bends useless for the optimiser.
TENDON_SMOOTHING = 5e-4


def _rootfinder(model):
    rf = _RF_CACHE.get(id(model))
    if rf is None:
        rf = ca.rootfinder(f"equilibrium_{id(model)}", "newton", model.residual,
                           {"abstol": 1e-10, "max_iter": 60, "line_search": True,
                            "error_on_fail": False})
        _RF_CACHE[id(model)] = rf
    return rf


def _assign_values(model, env, spec, stages, bends, tube_extra=0.0):
    """Numeric wall-piece and ring assignment for every stage from bends (n,) rad."""
    N = model.n
    S = len(SAMPLE_T)
    L = spec.segment_length
    out = []
    for m in stages:
        p = model.empty_params()
        sl = model.sl
        p[sl["base"]] = list(env.entry)
        on = (np.arange(N) < m).astype(float)
        p[sl["seg_on"]] = on
        z = np.zeros(model.nz)
        z[:m] = bends[:m]
        ev = model.evaluate(z, p)
        pm, phi = ev["pm"], ev["phi"].ravel()
        tdir = np.stack([np.cos(phi), np.sin(phi)], 1)
        X = (pm[:, None, :] + np.asarray(SAMPLE_T)[None, :, None] * L * tdir[:, None, :])
        idx, s, _lat, ok = env.assign(X.reshape(-1, 2))
        w = ok.astype(float) * np.repeat(on, S)
        rt, rc, rn = np.zeros(N), np.zeros((N, 2)), np.zeros((N, 2))
        rR, rw = np.ones(N), np.zeros(N)
        for ring in env.rings:
            w[np.abs(s - ring.s) < 0.5 * ring.thickness + 5e-4] = 0.0
            for i in range(m):
                along = float((ring.centre - pm[i]) @ tdir[i]) / L
                if -1e-9 <= along <= 1 + 1e-9:
                    rt[i], rc[i] = min(max(along, 0.0), 1.0), ring.centre
                    rn[i] = (-ring.axis[1], ring.axis[0])
                    rR[i], rw[i] = ring.inner_radius, 1.0
        out += [env.pts[idx].ravel(), env.nrm[idx].ravel(), env.rad[idx] + tube_extra, w,
                rt, rc.ravel(), rn.ravel(), rR, rw]
    return np.concatenate(out)
