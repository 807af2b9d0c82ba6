"""The planar quasi-static chain model, built once as CasADi expressions.

One :class:`ChainModel` holds, for a chain of at most ``n`` joints, the total
potential energy of the deployed body (docs/mechanics.md, "Energy") as a CasADi
SX graph, its equilibrium equations, a CasADi Newton ``rootfinder`` that solves
them (used numerically by the FTL simulator and symbolically, with exact
implicit derivatives, by :mod:`planner.mechanics.surrogate`), and a function that
reports contact forces and body geometry.

Unknowns ``z = (q_0 .. q_{n-1}, T_L, T_R)``: the signed joint bends (rad, > 0 = left
turn, docs/conventions.md), chain joint 0 being the most proximal deployed
joint, and the tensions (N) of the left and right tendon.  Parameters ``p`` are one
packed vector; :class:`Layout` names its slices.

Energy (all terms SI; sources in docs/mechanics.md):

* joints: ``1/2 sum_i K_i (q_i - Q_i)^2`` with K_i, Q_i the sum of the body and
  every FJM spanning joint i (combined stiffness and stiffness-weighted rest);
* tendons: the joint moments ``T_s c_i dl_s/dq_i``, ``l_s(q) = 2r (1 - cos(alpha -
  sigma_s q/2))`` the in-plane passage length of eq. (1) (s = L: sigma +1, R: -1); each
  tendon is anchored in the tip segment and runs through every deployed joint, so one
  tension loads all of them.  Each is length-controlled by its motor (Sec. IV: lengths
  from eq. 1): ``T_s = kt * sp(sum_i c_i (l_s(q_i) - l_s(0)) + pull_s)`` while it is
  held (``steer_s`` = 1; >= 0: a tendon cannot push), ``T_s = 0`` when it is loose;
  ``pull_s`` (m) is how far the motor has drawn it in, ``kt`` (N/m) the axial stiffness
  of tendon and drive, ``teps`` (m) the smoothing of the positive part (1e-5 m; the
  optimiser's surrogate uses a wider one);
* walls: ``1/2 k_c w sp(g)^2`` per body sample and wall side, ``g`` the penetration of
  the 15 mm body into the tube of the assigned centreline piece (lateral offset, fixed
  piece per solve), ``sp`` a C1 positive part (exactly zero out of contact); checkpoint
  rings: one more sample per segment at the ring's axial position (``ring_t``), against
  the ring's inner radius;
* dead loads: ``-(F_i . C_i + m_i phi_i)`` (friction of FJMs in their channels, as a force
  at the joint contact point C_i plus a couple on segment i), ``-F_s . x_s`` at the body
  samples (wall friction of the sliding body, lagged), gravity ``-W . c_i``.

Rolling caps (docs/conventions.md): segment ends are spheres of radius r; the
distal pole of one segment and the proximal pole of the next are joined by
``pm_next = pp - r t(phi) + 2 r t(phi + q/2) - r t(phi + q)``, the contact point is
``C = pp - r t(phi) + r t(phi + q/2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..fileio import atomic_write_bytes
from ..settings import env_flag

#: Axial sample positions along each segment (fraction of pole-to-pole length).
SAMPLE_T = (0.0, 0.5, 1.0)


def smooth_pos(g, eps):
    """C1 positive part of a penetration g (m): 0 for g <= 0, g^2/(2 eps) up to eps, then
    g - eps/2 (exactly zero out of contact, so "no touch" is exact).  SX or numpy."""
    if isinstance(g, (ca.SX, ca.MX, ca.DM)):
        return ca.if_else(g <= 0, 0, ca.if_else(g < eps, g * g / (2 * eps), g - eps / 2))
    g = np.asarray(g, float)
    return np.where(g <= 0, 0.0, np.where(g < eps, g * g / (2 * eps), g - eps / 2))


def smooth_pos_d(g, eps):
    """Derivative of :func:`smooth_pos`."""
    if isinstance(g, (ca.SX, ca.MX, ca.DM)):
        return ca.if_else(g <= 0, 0, ca.if_else(g < eps, g / eps, 1))
    g = np.asarray(g, float)
    return np.where(g <= 0, 0.0, np.where(g < eps, g / eps, 1.0))


@dataclass(frozen=True)
class Layout:
    """Slices of the packed parameter vector of a :class:`ChainModel`."""

    n: int
    n_samples: int
    n_rims: int

    def sizes(self):
        n, ns = self.n, self.n_samples
        return [("K", n), ("Q", n), ("tc", n), ("steer", 2),
                ("pull", 2), ("kt", 1), ("teps", 1), ("base", 3), ("s_first", 1), ("seg_on", n),
                ("samp_a", 2 * ns), ("samp_n", 2 * ns), ("samp_R", ns), ("samp_w", ns),
                ("samp_F", 2 * ns),
                ("ring_t", n), ("ring_c", 2 * n), ("ring_n", 2 * n), ("ring_R", n),
                ("ring_w", n),
 ("load_F", 2 * n), ("load_m", n),
                ("weight", 2), ("Kt", n), ("Qt", n), ("dbt", n)]

    def slices(self) -> dict:
        out, i = {}, 0
        for name, size in self.sizes():
            out[name] = slice(i, i + size)
            i += size
        return out

    @property
    def size(self) -> int:
        return sum(s for _, s in self.sizes())


class ChainModel:
    """CasADi model of a planar chain of up to ``n`` joints (see module docstring).

    Parameters
    ----------
    spec : RobotSpec (segment_length L, radius R, cap_radius r, tendon_polar alpha).
    n : number of joint slots (inactive ones are masked by ``seg_on`` = 0).
    n_rims : unused (kept for a stable signature): every segment has one ring sample.
    k_contact : N/m penalty stiffness; eps : m smoothing of the penalty.
    """

    def __init__(self, spec, n: int, n_rims: int, k_contact: float, eps: float,
                 k_limit: float = 2.0):
        self.spec = spec
        self.k_limit = float(k_limit)
        self.n = int(n)
        self.S = len(SAMPLE_T)
        self.layout = Layout(self.n, self.n * self.S, 0)
        del n_rims
        self.sl = self.layout.slices()
        self.k_contact = float(k_contact)
        self.eps = float(eps)
        self.nz = self.n + 2
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", self.layout.size)
        self.z_sym, self.p_sym = z, p
        E, cons, out = self._build(z, p)
        q = z[: self.n]
        grad = ca.gradient(E + self._tendon_work, q)
        res = ca.vertcat(grad, cons)
        self.energy = ca.Function("energy", [z, p], [E])
        self.residual = ca.Function("residual", [z, p], [res])
        self.residual_jac = ca.Function("residual_jac", [z, p],
                                        [res, ca.densify(ca.jacobian(res, z))])
        self.report = ca.Function("report", [z, p], [ca.densify(v) for v in out.values()])
        self.report_names = list(out.keys())
        self._num = None

    # ------------------------------------------------------------------ build
    def _build(self, z, p):
        sp = self.spec
        L, R, r, alpha = sp.segment_length, sp.radius, sp.cap_radius, sp.tendon_polar
        n, S, sl = self.n, self.S, self.sl
        kc, eps = self.k_contact, self.eps
        q, TL, TR = z[:n], z[n], z[n + 1]
        P = {k: p[v] for k, v in sl.items()}

        def tvec(a):
            return ca.vertcat(ca.cos(a), ca.sin(a))

        def nvec(a):
            return ca.vertcat(-ca.sin(a), ca.cos(a))

        x0, y0, h0 = P["base"][0], P["base"][1], P["base"][2]
        pp = ca.vertcat(x0, y0) + P["s_first"] * tvec(h0)   # distal pole of the stub
        phi = h0
        E = 0
        C_list, pm_list, pp_list, phi_list = [], [], [], []
        for i in range(n):
            qi = q[i]
            C = pp - r * tvec(phi) + r * tvec(phi + qi / 2)
            pm = pp - r * tvec(phi) + 2 * r * tvec(phi + qi / 2) - r * tvec(phi + qi)
            phi = phi + qi
            pp = pm + L * tvec(phi)
            C_list.append(C)
            pm_list.append(pm)
            pp_list.append(pp)
            phi_list.append(phi)
        # joints
        K, Q = P["K"], P["Q"]
        E += 0.5 * ca.sum1(K * (q - Q) ** 2)
        # jammed FJMs whose tip lies inside the joint's distal segment (rail tips): the
        # same spring about their rest ``Qt`` beyond a dead band ``dbt`` (rad), the free
        # tilt the FJM's play in its channel allows over the short overlap
        Kt, Qt, dbt = P["Kt"], P["Qt"], P["dbt"]
        for i in range(n):
            x = q[i] - Qt[i]
            E += 0.5 * Kt[i] * (smooth_pos(x - dbt[i], 1e-3) ** 2
                                + smooth_pos(-x - dbt[i], 1e-3) ** 2)
        # rolling caps collide beyond the maximum bend (15 deg, Sec. II / V-B): stiff stop
        qmax = sp.bend_limit_max
        for i in range(n):
            E += 0.5 * self.k_limit * (smooth_pos(q[i] - qmax, 1e-3) ** 2
                                       + smooth_pos(-q[i] - qmax, 1e-3) ** 2)
        # tendons (eq. 1, in-plane passage lengths of the left and right tendon), each
        # length-controlled (drawn in by ``pull``), elastic (kt N/m), tension >= 0 (a
        # tendon cannot push): stretch = passage length beyond the available length
        l0 = 2 * r * (1 - ca.cos(alpha))
        lL = 2 * r * (1 - ca.cos(alpha - q / 2))
        lR = 2 * r * (1 - ca.cos(alpha + q / 2))
        stL = ca.sum1(P["tc"] * (lL - l0)) + P["pull"][0]
        stR = ca.sum1(P["tc"] * (lR - l0)) + P["pull"][1]
        cons = ca.vertcat(TL - P["steer"][0] * P["kt"] * smooth_pos(stL, P["teps"]),
                          TR - P["steer"][1] * P["kt"] * smooth_pos(stR, P["teps"]))
        self._tendon_work = TL * ca.sum1(P["tc"] * lL) + TR * ca.sum1(P["tc"] * lR)
        # walls (tube samples)
        samp_f, samp_fv = [], []
        sa, sn = P["samp_a"], P["samp_n"]
        for i in range(n):
            tdir, ndir = tvec(phi_list[i]), nvec(phi_list[i])
            del ndir
            for k, tk in enumerate(SAMPLE_T):
                j = i * S + k
                x = pm_list[i] + (tk * L) * tdir
                a = sa[2 * j: 2 * j + 2]
                nr = sn[2 * j: 2 * j + 2]
                y = ca.dot(nr, x - a)
                gl = y + R - P["samp_R"][j]
                gr = -y + R - P["samp_R"][j]
                w = P["samp_w"][j] * P["seg_on"][i]
                E += -ca.dot(P["samp_F"][2 * j: 2 * j + 2], x) * P["seg_on"][i]
                spl, spr = smooth_pos(gl, eps), smooth_pos(gr, eps)
                E += 0.5 * kc * w * (spl ** 2 + spr ** 2)
                fl = kc * w * spl * smooth_pos_d(gl, eps)
                fr = kc * w * spr * smooth_pos_d(gr, eps)
                samp_f.append(fl + fr)
                samp_fv.append((fr - fl) * nr)
        # checkpoint rings: one extra sample per segment at the axial position ``ring_t``
        # of the ring it is passing (re-assigned between solves), against the ring's
        # inner radius: the ring may be narrower than the tube (the paper's test rig)
        ring_f = []
        for i in range(n):
            tdir = tvec(phi_list[i])
            x = pm_list[i] + (P["ring_t"][i] * L) * tdir
            c = P["ring_c"][2 * i: 2 * i + 2]
            nr = P["ring_n"][2 * i: 2 * i + 2]
            y = ca.dot(nr, x - c)
            gl = y + R - P["ring_R"][i]
            gr = -y + R - P["ring_R"][i]
            w = P["ring_w"][i] * P["seg_on"][i]
            spl, spr = smooth_pos(gl, eps), smooth_pos(gr, eps)
            E += 0.5 * kc * w * (spl ** 2 + spr ** 2)
            ring_f.append(kc * w * (spl * smooth_pos_d(gl, eps) + spr * smooth_pos_d(gr, eps)))
        # dead loads and gravity
        for i in range(n):
            F = P["load_F"][2 * i: 2 * i + 2]
            E += -(ca.dot(F, C_list[i]) + P["load_m"][i] * phi_list[i])
            c = pm_list[i] + 0.5 * L * tvec(phi_list[i])
            E += -P["seg_on"][i] * ca.dot(P["weight"], c)
        out = {
            "C": ca.horzcat(*C_list).T,
            "pm": ca.horzcat(*pm_list).T,
            "pp": ca.horzcat(*pp_list).T,
            "phi": ca.vertcat(*phi_list),
            "samp_f": ca.vertcat(*samp_f),
            "samp_fv": ca.horzcat(*samp_fv).T,
            "ring_f": ca.vertcat(*ring_f),
        }
        return E, cons, out

    # ------------------------------------------------------------------ numeric use
    def empty_params(self) -> np.ndarray:
        """A zero parameter vector with sensible neutral values (K = 1, w = 0)."""
        p = np.zeros(self.layout.size)
        p[self.sl["K"]] = 1.0
        p[self.sl["teps"]] = 1e-5
        p[self.sl["samp_R"]] = 1.0
        p[self.sl["ring_R"]] = 1.0
        return p

    def wait_compiled(self, timeout: float = 300.0) -> bool:
        """Wait for this model's background C compilation (see ``_NumericFns``); True if
        the compiled library is in use afterwards."""
        return self._numeric().wait_compiled(timeout)

    def _numeric(self):
        if self._num is None:
            self._num = _NumericFns(self)
        return self._num

    def solve(self, z0: np.ndarray, p: np.ndarray, tol: float = 1e-9, max_iter: int = 80,
              reference: bool = False):
        """Damped Newton on the equilibrium equations from ``z0`` (numeric, same graph).

        ``z0`` (n+2,) start, ``p`` (layout.size,) packed parameters.  Returns ``(z (n+2,),
        max |residual|)``; the residual's units are N m (joint moments) and N (tendon
        tensions).  Algorithm (docs/mechanics.md, "Numerics"): capped full Newton steps
        (at most 5 deg per joint), a shift of the joint block when a step would go uphill
        in energy, the best iterate kept; Levenberg-Marquardt from it if that does not
        reach ``tol``.

        The fast path runs the whole loop in the model's compiled C library (one call, no
        Python round trips; same algorithm, LU with partial pivoting and a Jacobi
        eigenvalue instead of LAPACK's); ``reference=True`` (or no compiled library yet)
        runs the plain Python loop, on CasADi's VM with ``reference=True``."""
        num = self._numeric()
        if not reference:
            out = num.newton(z0, p, tol, max_iter)
            if out is not None:
                return out
        return self._solve_py(num.resjac_vm if reference else num.resjac, z0, p, tol,
                              max_iter)

    def _solve_py(self, resjac, z0, p, tol, max_iter):
        """The Python reference of :meth:`solve` (``resjac(z, p) -> (r, J)``)."""
        z = np.array(z0, float)
        r, J = resjac(z, p)
        nr = float(np.max(np.abs(r)))
        best = (z.copy(), nr)
        # 1) capped full Newton steps (non-monotone: contact kinks make the residual rise
        #    for a step or two), keeping the best iterate
        for _ in range(max_iter // 2):
            if not np.isfinite(nr) or nr < tol:
                break
            try:
                dz = np.linalg.solve(J, -r)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(dz)):
                break
            n = self.n
            if float(r[:n] @ dz[:n]) > 0:
                # uphill in energy (negative curvature, e.g. gravity on rolling caps):
                # shift the joint block until it is positive definite
                Jq = 0.5 * (J[:n, :n] + J[:n, :n].T)
                lam_min = float(np.linalg.eigvalsh(Jq)[0])
                scale = max(float(np.trace(Jq)) / n, 1e-12)
                Jr = J.copy()
                Jr[:n, :n] += (max(-lam_min, 0.0) + 1e-3 * scale) * np.eye(n)
                dz = np.linalg.solve(Jr, -r)
            big = np.max(np.abs(dz[: self.n]))
            if big > 0.087:             # at most 5 deg per joint per step
                dz *= 0.087 / big
            z = z + dz
            r, J = resjac(z, p)
            nr = float(np.max(np.abs(r)))
            if np.isfinite(nr) and nr < best[1]:
                best = (z.copy(), nr)
        if best[1] < tol:
            return best
        # 2) Levenberg-Marquardt from the best iterate (monotone in the 2-norm, robust)
        z, nr = best
        r, J = resjac(z, p)
        n2 = float(r @ r)
        lam = 1e-6 * float(np.trace(J.T @ J)) / len(z) + 1e-30
        for _ in range(max_iter):
            if nr < tol:
                break
            JtJ = J.T @ J
            g = J.T @ r
            accepted = False
            for _lm in range(25):
                dz = np.linalg.solve(JtJ + lam * np.eye(len(z)), -g)
                zt = z + dz
                rt, Jt = resjac(zt, p)
                nt2 = float(rt @ rt)
                if np.isfinite(nt2) and nt2 < n2:
                    accepted = True
                    lam = max(lam * 0.1, 1e-30)
                    break
                lam *= 10.0
            if not accepted:
                break
            z, r, J, n2 = zt, rt, Jt, nt2
            nr = float(np.max(np.abs(r)))
        return z, nr

    def evaluate(self, z: np.ndarray, p: np.ndarray, reference: bool = False) -> dict:
        """Geometry and contact forces at ``z`` (n+2,) with parameters ``p``: a dict of
        numpy arrays (SI; see ``report_names``: C, pm, pp (n, 2) m, phi (n, 1) rad,
        samp_f (n S, 1) N, samp_fv (n S, 2) N, ring_f (n, 1) N).  ``reference=True``
        evaluates on CasADi's VM (else the compiled library once it is loaded)."""
        num = self._numeric()
        return num.report_vm(z, p) if reference else num.report(z, p)


def _cache_dir():
    import os
    from pathlib import Path
    d = os.environ.get("JSNAKE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "jsnake")
    return Path(d)


#: C source of :meth:`ChainModel.solve`'s loop, appended to the CasADi-generated code of
#: ``residual_jac`` (it calls it directly); ``@NAME@`` are filled in per model.
_NEWTON_C = r"""
/* ---- jsnake: damped Newton + Levenberg-Marquardt driver (ChainModel.solve in C) ---- */
#include <math.h>
#include <string.h>
#define JS_NZ @NZ@
#define JS_NQ @NQ@
#define JS_SZARG @SZARG@
#define JS_SZRES @SZRES@
#define JS_SZIW @SZIW@
#define JS_SZW @SZW@

static int js_rj(const double *z, const double *p, double *r, double *J, casadi_int *iw,
                 double *w) {
  const casadi_real *arg[JS_SZARG];
  casadi_real *res[JS_SZRES];
  arg[0] = z; arg[1] = p; res[0] = r; res[1] = J;
  return residual_jac(arg, res, iw, w, 0);
}

/* max |x_i|, NaN if any entry is NaN (as numpy's max(abs(x))) */
static double js_maxabs(const double *x, int n) {
  double m = 0.0;
  for (int i = 0; i < n; ++i) {
    double a = fabs(x[i]);
    if (a != a) return a;
    if (a > m) m = a;
  }
  return m;
}

/* Solve A x = b (A n x n column-major, overwritten; b overwritten by x) by LU with
   partial pivoting (LAPACK dgesv's algorithm).  1 if a pivot is exactly zero. */
static int js_lusolve(int n, double *A, double *b) {
  for (int k = 0; k < n; ++k) {
    int pk = k;
    double amax = fabs(A[k + k * n]);
    for (int i = k + 1; i < n; ++i) {
      double a = fabs(A[i + k * n]);
      if (a > amax) { amax = a; pk = i; }
    }
    if (amax == 0.0) return 1;
    if (pk != k) {
      for (int j = 0; j < n; ++j) {
        double t = A[k + j * n]; A[k + j * n] = A[pk + j * n]; A[pk + j * n] = t;
      }
      double t = b[k]; b[k] = b[pk]; b[pk] = t;
    }
    double inv = 1.0 / A[k + k * n];
    for (int i = k + 1; i < n; ++i) A[i + k * n] *= inv;
    for (int j = k + 1; j < n; ++j) {
      double akj = A[k + j * n];
      if (akj != 0.0)
        for (int i = k + 1; i < n; ++i) A[i + j * n] -= A[i + k * n] * akj;
    }
    double bk = b[k];
    for (int i = k + 1; i < n; ++i) b[i] -= A[i + k * n] * bk;
  }
  for (int k = n - 1; k >= 0; --k) {
    b[k] /= A[k + k * n];
    double bk = b[k];
    for (int i = 0; i < k; ++i) b[i] -= A[i + k * n] * bk;
  }
  return 0;
}

/* Smallest eigenvalue of the symmetric n x n matrix S (column-major, overwritten):
   cyclic Jacobi rotations until the off-diagonal part is negligible. */
static double js_eigmin(int n, double *S) {
  for (int sweep = 0; sweep < 100; ++sweep) {
    double off = 0.0, dia = 0.0;
    for (int j = 0; j < n; ++j) {
      dia += S[j + j * n] * S[j + j * n];
      for (int i = 0; i < j; ++i) off += S[i + j * n] * S[i + j * n];
    }
    if (!(off > 1e-32 * dia) || off == 0.0) break;
    for (int pp = 0; pp < n - 1; ++pp)
      for (int q = pp + 1; q < n; ++q) {
        double apq = S[pp + q * n];
        if (apq == 0.0) continue;
        double app = S[pp + pp * n], aqq = S[q + q * n];
        double theta = (aqq - app) / (2.0 * apq);
        double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
        double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
        for (int k = 0; k < n; ++k) {
          double skp = S[k + pp * n], skq = S[k + q * n];
          S[k + pp * n] = c * skp - s * skq;
          S[k + q * n] = s * skp + c * skq;
        }
        for (int k = 0; k < n; ++k) {
          double spk = S[pp + k * n], sqk = S[q + k * n];
          S[pp + k * n] = c * spk - s * sqk;
          S[q + k * n] = s * spk + c * sqk;
        }
        S[pp + q * n] = 0.0; S[q + pp * n] = 0.0;
      }
  }
  double m = S[0];
  for (int i = 1; i < n; ++i) if (S[i + i * n] < m) m = S[i + i * n];
  return m;
}

CASADI_SYMBOL_EXPORT int jsnake_newton_work(void) {
  return 8 * JS_NZ + 4 * JS_NZ * JS_NZ + JS_NQ * JS_NQ + JS_SZW + 8;
}

/* ChainModel.solve (same algorithm, see its docstring): z0 (NZ,), p, tol, max_iter ->
   zo (NZ,), info = (max |residual|, residual evaluations, phase: 1 Newton, 2 LM,
   shifted Newton steps).
   Returns 0, or 1 where numpy's solve would raise LinAlgError (the caller then reruns
   the Python reference, which raises the same). */
CASADI_SYMBOL_EXPORT int jsnake_newton(const double *z0, const double *p, double tol,
                                       int max_iter, double *zo, double *info, double *wk) {
  const int nz = JS_NZ, n = JS_NQ;
  double *z = wk, *r = z + nz, *dz = r + nz, *zb = dz + nz, *zt = zb + nz, *rt = zt + nz;
  double *g = rt + nz, *J = g + nz, *A = J + nz * nz, *Jt = A + nz * nz;
  double *JtJ = Jt + nz * nz, *Q = JtJ + nz * nz, *cw = Q + n * n;
  casadi_int iw[JS_SZIW + 1];
  int nev = 0, nsh = 0;
  memcpy(z, z0, nz * sizeof(double));
  js_rj(z, p, r, J, iw, cw); ++nev;
  double nr = js_maxabs(r, nz);
  memcpy(zb, z, nz * sizeof(double));
  double nb = nr;
  for (int it = 0; it < max_iter / 2; ++it) {
    if (!isfinite(nr) || nr < tol) break;
    memcpy(A, J, nz * nz * sizeof(double));
    for (int i = 0; i < nz; ++i) dz[i] = -r[i];
    if (js_lusolve(nz, A, dz)) break;
    int fin = 1;
    for (int i = 0; i < nz; ++i) if (!isfinite(dz[i])) fin = 0;
    if (!fin) break;
    double rd = 0.0;
    for (int i = 0; i < n; ++i) rd += r[i] * dz[i];
    if (rd > 0) {
      double tr = 0.0;
      ++nsh;
      for (int j = 0; j < n; ++j)
        for (int i = 0; i < n; ++i) Q[i + j * n] = 0.5 * (J[i + j * nz] + J[j + i * nz]);
      for (int i = 0; i < n; ++i) tr += Q[i + i * n];
      double lmin = js_eigmin(n, Q);
      double scale = tr / n;
      if (!(scale >= 1e-12)) scale = (scale != scale) ? scale : 1e-12;
      double sh = (-lmin > 0.0 || -lmin != -lmin ? -lmin : 0.0) + 1e-3 * scale;
      memcpy(A, J, nz * nz * sizeof(double));
      for (int i = 0; i < n; ++i) A[i + i * nz] += sh;
      for (int i = 0; i < nz; ++i) dz[i] = -r[i];
      if (js_lusolve(nz, A, dz)) return 1;
    }
    double big = js_maxabs(dz, n);
    if (big > 0.087) {
      double s = 0.087 / big;
      for (int i = 0; i < nz; ++i) dz[i] *= s;
    }
    for (int i = 0; i < nz; ++i) z[i] += dz[i];
    js_rj(z, p, r, J, iw, cw); ++nev;
    nr = js_maxabs(r, nz);
    if (isfinite(nr) && nr < nb) { memcpy(zb, z, nz * sizeof(double)); nb = nr; }
  }
  if (nb < tol) {
    memcpy(zo, zb, nz * sizeof(double));
    info[0] = nb; info[1] = nev; info[2] = 1; info[3] = nsh;
    return 0;
  }
  /* Levenberg-Marquardt from the best iterate (monotone in the 2-norm) */
  memcpy(z, zb, nz * sizeof(double));
  nr = nb;
  js_rj(z, p, r, J, iw, cw); ++nev;
  double n2 = 0.0, tjj = 0.0;
  for (int i = 0; i < nz; ++i) n2 += r[i] * r[i];
  for (int i = 0; i < nz * nz; ++i) tjj += J[i] * J[i];
  double lam = 1e-6 * tjj / nz + 1e-30;
  for (int it = 0; it < max_iter; ++it) {
    if (nr < tol) break;
    for (int j = 0; j < nz; ++j) {
      double gj = 0.0;
      for (int k = 0; k < nz; ++k) gj += J[k + j * nz] * r[k];
      g[j] = gj;
      for (int i = 0; i <= j; ++i) {
        double s = 0.0;
        for (int k = 0; k < nz; ++k) s += J[k + i * nz] * J[k + j * nz];
        JtJ[i + j * nz] = s; JtJ[j + i * nz] = s;
      }
    }
    int accepted = 0;
    double nt2 = 0.0;
    for (int lm = 0; lm < 25; ++lm) {
      memcpy(A, JtJ, nz * nz * sizeof(double));
      for (int i = 0; i < nz; ++i) { A[i + i * nz] += lam; dz[i] = -g[i]; }
      if (js_lusolve(nz, A, dz)) return 1;
      for (int i = 0; i < nz; ++i) zt[i] = z[i] + dz[i];
      js_rj(zt, p, rt, Jt, iw, cw); ++nev;
      nt2 = 0.0;
      for (int i = 0; i < nz; ++i) nt2 += rt[i] * rt[i];
      if (isfinite(nt2) && nt2 < n2) {
        accepted = 1;
        lam = lam * 0.1 > 1e-30 ? lam * 0.1 : 1e-30;
        break;
      }
      lam *= 10.0;
    }
    if (!accepted) break;
    double *t;
    memcpy(z, zt, nz * sizeof(double));
    t = r; r = rt; rt = t;
    t = J; J = Jt; Jt = t;
    n2 = nt2;
    nr = js_maxabs(r, nz);
  }
  memcpy(zo, z, nz * sizeof(double));
  info[0] = nr; info[1] = nev; info[2] = 2; info[3] = nsh;
  return 0;
}
"""


#: C source of the windowed nearest-sample search of :meth:`Env.assign` (with a route
#: guess): for each point, the nearest of the samples ``c-k .. c+k`` (clipped) around
#: ``c = searchsorted(s, s_guess)``, then its projected arc length, lateral offset and the
#: "far" test that sends a point to the global search (done in numpy by the caller).
_ASSIGN_C = r"""
#include <math.h>
int jsnake_assign(int N, const double *x, const double *sg, int k, int M,
                  const double *s, const double *pts, const double *tan, const double *nrm,
                  const double *rad, const unsigned char *valid, long long *idx,
                  double *so, double *lat, unsigned char *ok) {
  int nfar = 0;
  for (int a = 0; a < N; ++a) {
    double v = sg[a], xa = x[2 * a], ya = x[2 * a + 1];
    int lo = 0, hi = M;              /* numpy searchsorted, side "left" */
    while (lo < hi) {
      int mid = lo + (hi - lo) / 2;
      if (s[mid] < v) lo = mid + 1; else hi = mid;
    }
    int c = lo > M - 1 ? M - 1 : lo;
    int best = -1;
    double bd = 0.0;
    for (int o = -k; o <= k; ++o) {
      int j = c + o;
      j = j < 0 ? 0 : (j > M - 1 ? M - 1 : j);
      double dx = xa - pts[2 * j], dy = ya - pts[2 * j + 1];
      double d2 = dx * dx + dy * dy;
      if (best < 0 || d2 < bd) { best = j; bd = d2; }
    }
    double rx = xa - pts[2 * best], ry = ya - pts[2 * best + 1];
    double along = rx * tan[2 * best] + ry * tan[2 * best + 1];
    double rr = rad[best] + 0.005;
    int far = (fabs(along) > 1e-3 && valid[best]) || bd > rr * rr;
    nfar += far;
    idx[a] = best;
    so[a] = s[best] + along;
    lat[a] = rx * nrm[2 * best] + ry * nrm[2 * best + 1];
    ok[a] = valid[best] && fabs(along) < 2e-3;
  }
  return nfar;
}

/* FtlSimulator._assign in one call (see its numpy reference): body samples of the
   deployed segments from the report (pm (n, 2) C order, phi (n,)), their tube samples
   (windowed search around the slot guess), wall weights, the ring samples, written into
   the packed parameters P at the offsets off = (ring_t, ring_c, ring_n, ring_R, ring_w,
   samp_a, samp_n, samp_R, samp_w).  Returns the number of samples that need the global
   search (then nothing is written: the caller runs the numpy path). */
int jsnake_assign_state(int mj, int N, int S, const double *T, const double *tl,
                        double frac, double L,
                        const double *pm, const double *phi, int k, int M,
                        const double *s, const double *pts, const double *tan,
                        const double *nrm, const double *rad, const unsigned char *valid,
                        int nr, const double *rs, const double *rh, const double *rcen,
                        const double *rnrm, const double *rrad, double tube_extra,
                        double gap_reach,
                        double *P, const long long *off, long long *idx, double *so,
                        double *X, long long *ring_of) {
  int nS = N * S, n = mj * S;
  double sg[4096], lat[4096];
  unsigned char ok[4096];
  if (n > 4096) return -1;
  for (int i = 0; i < mj; ++i) {
    double c = cos(phi[i]), sn = sin(phi[i]);
    for (int j = 0; j < S; ++j) {
      int a = i * S + j;
      X[2 * a] = pm[2 * i] + tl[j] * c;
      X[2 * a + 1] = pm[2 * i + 1] + tl[j] * sn;
      sg[a] = ((frac + (double)i) + T[j]) * L;
    }
  }
  int nfar = jsnake_assign(n, X, sg, k, M, s, pts, tan, nrm, rad, valid, idx, so, lat, ok);
  if (nfar) return nfar;
  for (int a = n; a < nS; ++a) { idx[a] = 0; so[a] = 0.0; ok[a] = 0; }
  double *rt = P + off[0], *rc = P + off[1], *rn = P + off[2], *rR = P + off[3];
  double *rw = P + off[4], *sa = P + off[5], *sn_ = P + off[6], *sR = P + off[7];
  double *sw = P + off[8];
  for (int a = 0; a < nS; ++a) {
    double w = ok[a] ? 1.0 : 0.0;
    for (int q = 0; q < nr; ++q)
      if (fabs(so[a] - rs[q]) < rh[q] + 5e-4) w = 0.0;
    sw[a] = w;
    long long b = idx[a];
    sa[2 * a] = pts[2 * b]; sa[2 * a + 1] = pts[2 * b + 1];
    sn_[2 * a] = nrm[2 * b]; sn_[2 * a + 1] = nrm[2 * b + 1];
    sR[a] = rad[b] + tube_extra;
  }
  for (int i = 0; i < N; ++i) {
    rt[i] = 0.0; rc[2 * i] = 0.0; rc[2 * i + 1] = 0.0; rn[2 * i] = 0.0;
    rn[2 * i + 1] = 0.0; rR[i] = 1.0; rw[i] = 0.0; ring_of[i] = -1;
    if (i >= mj) continue;
    double c = cos(phi[i]), sn = sin(phi[i]);
    for (int q = nr - 1; q >= 0; --q) {
      double al = ((rcen[2 * q] - pm[2 * i]) * c + (rcen[2 * q + 1] - pm[2 * i + 1]) * sn) / L;
      if (al >= -1e-9 && al <= 1.0 + 1e-9) {
        rt[i] = al < 0.0 ? 0.0 : (al > 1.0 ? 1.0 : al);
        rc[2 * i] = rcen[2 * q]; rc[2 * i + 1] = rcen[2 * q + 1];
        rn[2 * i] = rnrm[2 * q]; rn[2 * i + 1] = rnrm[2 * q + 1];
        rR[i] = rrad[q]; rw[i] = 1.0; ring_of[i] = q;
        break;
      }
    }
  }
  /* a ring in the gap between two rolling caps (no segment spans it): the nearer free
     segment end takes it (RING_GAP_REACH, see FtlSimulator._assign_py) */
  for (int q = 0; q < nr; ++q) {
    int taken = 0;
    for (int i = 0; i < mj; ++i) taken |= ring_of[i] == q;
    if (taken) continue;
    int bi = -1;
    double bo = 0.0, ba = 0.0;
    for (int i = 0; i < mj; ++i) {
      if (ring_of[i] >= 0) continue;
      double c = cos(phi[i]), sn = sin(phi[i]);
      double al = ((rcen[2 * q] - pm[2 * i]) * c + (rcen[2 * q + 1] - pm[2 * i + 1]) * sn) / L;
      double o = al > 1.0 ? al - 1.0 : -al;
      if (o <= gap_reach / L && (bi < 0 || o < bo)) { bi = i; bo = o; ba = al; }
    }
    if (bi >= 0) {
      rt[bi] = ba < 0.0 ? 0.0 : 1.0;
      rc[2 * bi] = rcen[2 * q]; rc[2 * bi + 1] = rcen[2 * q + 1];
      rn[2 * bi] = rnrm[2 * q]; rn[2 * bi + 1] = rnrm[2 * q + 1];
      rR[bi] = rrad[q]; rw[bi] = 1.0; ring_of[bi] = q;
    }
  }
  return 0;
}

/* metrics.rasterise for many rectangles at once (same arithmetic, see it): OR each
   rectangle (x, y, heading, length) of full width ``width`` into grid (ny, nx) of cell
   centres xs (nx,), ys (ny,), lower-left corner (ox, oy), cell size res. */
void jsnake_rasterise(int k, const double *rects, double ox, double oy, int ny, int nx,
                      double res, double width, const double *xs, const double *ys,
                      unsigned char *grid) {
  double hw = 0.5 * width;
  for (int r = 0; r < k; ++r) {
    double x = rects[4 * r], y = rects[4 * r + 1], h = rects[4 * r + 2];
    double ln = rects[4 * r + 3];
    double c = cos(h), s = sin(h);
    double ex[4] = {x + (-hw), (x + ln * c) + (-hw), x + hw, (x + ln * c) + hw};
    double ey[4] = {y + (-hw), (y + ln * s) + (-hw), y + hw, (y + ln * s) + hw};
    double exmin = ex[0], exmax = ex[0], eymin = ey[0], eymax = ey[0];
    for (int q = 1; q < 4; ++q) {
      if (ex[q] < exmin) exmin = ex[q];
      if (ex[q] > exmax) exmax = ex[q];
      if (ey[q] < eymin) eymin = ey[q];
      if (ey[q] > eymax) eymax = ey[q];
    }
    int i0 = (int)((exmin - ox) / res) - 1, i1 = (int)((exmax - ox) / res) + 2;
    int j0 = (int)((eymin - oy) / res) - 1, j1 = (int)((eymax - oy) / res) + 2;
    if (i0 < 0) i0 = 0;
    if (j0 < 0) j0 = 0;
    if (i1 > nx) i1 = nx;
    if (j1 > ny) j1 = ny;
    if (i0 >= i1 || j0 >= j1) continue;
    for (int j = j0; j < j1; ++j) {
      double Y = ys[j] - y;
      unsigned char *row = grid + (long long)j * nx;
      /* the cells that can pass on this row: the X interval where 0 <= a <= ln and
         |b| <= hw (a, b linear in X), widened by 2 cells against round-off; the exact
         test below decides every cell in it, so the grid is the same */
      double xlo = -1e300, xhi = 1e300;
      if (fabs(c) > 1e-9) {
        double t0 = (0.0 - Y * s) / c, t1 = (ln - Y * s) / c;
        double a0 = t0 < t1 ? t0 : t1, a1 = t0 < t1 ? t1 : t0;
        if (a0 > xlo) xlo = a0;
        if (a1 < xhi) xhi = a1;
      }
      if (fabs(s) > 1e-9) {
        double t0 = (Y * c - hw) / s, t1 = (Y * c + hw) / s;
        double b0 = t0 < t1 ? t0 : t1, b1 = t0 < t1 ? t1 : t0;
        if (b0 > xlo) xlo = b0;
        if (b1 < xhi) xhi = b1;
      }
      int ia = i0, ib = i1;
      if (xlo > -1e299) {
        double f = (x + xlo - ox) / res - 2.0;
        if (f > (double)ia) ia = f < (double)ib ? (int)f : ib;
      }
      if (xhi < 1e299) {
        double f = (x + xhi - ox) / res + 3.0;
        if (f < (double)ib) ib = f > (double)ia ? (int)f : ia;
      }
      for (int i = ia; i < ib; ++i) {
        double X = xs[i] - x;
        double a = X * c + Y * s;
        double b = (-X) * s + Y * c;
        if (a >= 0 && a <= ln && fabs(b) <= hw) row[i] = 1;
      }
    }
  }
}
"""

_KERNELS: list = []


def assign_kernel():
    """The ctypes handle of the compiled :data:`_ASSIGN_C` (built once, cached like the
    models' libraries; tiny, so compiled in the foreground), or None (no gcc, or
    ``JSNAKE_NO_JIT=1``): then :meth:`Env.assign` stays on numpy."""
    if _KERNELS:
        return _KERNELS[0]
    import ctypes
    import hashlib
    import shutil
    fn = None
    if not env_flag("JSNAKE_NO_JIT") and shutil.which("gcc") is not None:
        h = hashlib.sha256(_ASSIGN_C.encode()).hexdigest()[:16]
        so = _cache_dir() / f"jsnake_assign_{h}.so"
        if so.exists() or _build_so(_ASSIGN_C, so):
            try:
                fn = ctypes.CDLL(str(so)).jsnake_assign
                fn._jsnake_so = str(so)
                i, vp = ctypes.c_int, ctypes.c_void_p
                fn.argtypes = [i, vp, vp, i, i] + [vp] * 10
                fn.restype = i
            except (OSError, AttributeError):
                fn = None
    st = None
    if fn is not None:
        try:
            st = ctypes.CDLL(str(so)).jsnake_assign_state
            i, vp, d = ctypes.c_int, ctypes.c_void_p, ctypes.c_double
            st.argtypes = ([i, i, i, vp, vp, d, d, vp, vp, i, i] + [vp] * 6 + [i] + [vp] * 5
                           + [d, d] + [vp] * 6)
            st.restype = i
        except (OSError, AttributeError):
            st = None
    _KERNELS.append(fn)
    _KERNELS.append(st)
    return fn


def assign_state_kernel():
    """ctypes handle of ``jsnake_assign_state`` (``FtlSimulator._assign`` in C), or None."""
    assign_kernel()
    return _KERNELS[1]


def rasterise_kernel():
    """ctypes handle of ``jsnake_rasterise`` (:func:`planner.metrics.rasterise` for many
    rectangles in one call, same arithmetic), or None (no compiler: numpy)."""
    assign_kernel()
    if len(_KERNELS) < 3:
        import ctypes
        fn = None
        if _KERNELS[0] is not None:
            try:
                fn = ctypes.CDLL(_KERNELS[0]._jsnake_so).jsnake_rasterise
                i, vp, d = ctypes.c_int, ctypes.c_void_p, ctypes.c_double
                fn.argtypes = [i, vp, d, d, i, i, d, d, vp, vp, vp]
                fn.restype = None
            except (OSError, AttributeError):
                fn = None
        _KERNELS.append(fn)
    return _KERNELS[2]


#: C source of one state's compiled steps (FtlSimulator.solve_state's fast path), in the
#: model library after :data:`_NEWTON_C` and :data:`_ASSIGN_C`: the report (``report_c``,
#: C-order outputs in one buffer), report + sample assignment, and solve + report + the
#: largest sample displacement since the assignment.
_STATE_C = r"""
#define JS_RSZARG @RSZARG@
#define JS_RSZRES @RSZRES@
#define JS_RSZIW @RSZIW@
#define JS_NOUT @NOUT@
#define JS_PM @PMOFF@
#define JS_PHI @PHIOFF@
static const long long js_rep_off[JS_NOUT] = {@REPOFF@};

static void js_report(const double *z, const double *p, double *buf, double *w) {
  const casadi_real *arg[JS_RSZARG];
  casadi_real *res[JS_RSZRES];
  casadi_int iw[JS_RSZIW + 1];
  arg[0] = z; arg[1] = p;
  for (int k = 0; k < JS_NOUT; ++k) res[k] = buf + js_rep_off[k];
  report_c(arg, res, iw, w, 0);
}

/* max |X_new - lastX| over the mj S body samples of the report in buf (NaN if any is) */
static double js_moved(int mj, int S, const double *tl, const double *buf,
                       const double *lastX) {
  const double *pm = buf + JS_PM, *phi = buf + JS_PHI;
  double m = 0.0;
  for (int i = 0; i < mj; ++i) {
    double c = cos(phi[i]), sn = sin(phi[i]);
    for (int j = 0; j < S; ++j) {
      int a = i * S + j;
      double dx = fabs((pm[2 * i] + tl[j] * c) - lastX[2 * a]);
      double dy = fabs((pm[2 * i + 1] + tl[j] * sn) - lastX[2 * a + 1]);
      if (dx != dx) return dx;
      if (dy != dy) return dy;
      if (dx > m) m = dx;
      if (dy > m) m = dy;
    }
  }
  return m;
}

CASADI_SYMBOL_EXPORT int jsnake_state_work(void) {
  return jsnake_newton_work() + @RSZW@ + 8;
}

/* jsnake_newton, then the report at the solution into buf and, into info[4], the
   largest sample displacement from lastX (mj S samples of offsets tl). */
CASADI_SYMBOL_EXPORT int jsnake_solve_report(const double *z0, const double *p, double tol,
                                             int max_iter, double *zo, double *info,
                                             double *wk, double *buf, int mj, int S,
                                             const double *tl, const double *lastX) {
  int rc = jsnake_newton(z0, p, tol, max_iter, zo, info, wk);
  if (rc) return rc;
  js_report(zo, p, buf, wk + jsnake_newton_work());
  info[4] = js_moved(mj, S, tl, buf, lastX);
  return 0;
}

/* The report at (z, P) into buf, then jsnake_assign_state on its geometry.  ctx: the
   pointers (T, tl, s, pts, tan, nrm, rad, valid, rs, rh, rcen, rnrm, rrad, off) and the
   integers (N, S, k, M, nr) as 64-bit words; dctx = (L, tube_extra, gap_reach). */
CASADI_SYMBOL_EXPORT int jsnake_report_assign(const double *z, double *P, double *buf,
                                              double *wk, const long long *ctx,
                                              const double *dctx, int mj, double frac,
                                              long long *idx, double *so, double *X,
                                              long long *ring_of) {
  js_report(z, P, buf, wk);
  const double **c = (const double **)ctx;
  return jsnake_assign_state(mj, (int)ctx[14], (int)ctx[15], c[0], c[1], frac, dctx[0],
                             buf + JS_PM, buf + JS_PHI, (int)ctx[16], (int)ctx[17], c[2],
                             c[3], c[4], c[5], c[6], (const unsigned char *)c[7],
                             (int)ctx[18], c[8], c[9], c[10], c[11], c[12], dctx[1], dctx[2],
                             P,
                             (const long long *)c[13], idx, so, X, ring_of);
}
"""


def _report_layout(rep):
    """(offsets (n_out,), sizes (n_out,)) of the outputs of ``rep`` in one buffer."""
    sizes = [rep.sparsity_out(k).nnz() for k in range(rep.n_out())]
    offs = list(np.cumsum([0] + sizes[:-1]))
    return [int(o) for o in offs], sizes


def _newton_source(model, rep) -> str:
    """The C code appended to ``model``'s CasADi functions (``rep``: its
    :func:`_report_c`): :data:`_NEWTON_C`, :data:`_ASSIGN_C` and :data:`_STATE_C` with
    the model's sizes filled in."""
    f = model.residual_jac
    offs, _sizes = _report_layout(rep)
    names = model.report_names
    subs = {"NZ": model.nz, "NQ": model.n, "SZARG": max(f.sz_arg(), 2),
            "SZRES": max(f.sz_res(), 2), "SZIW": f.sz_iw(), "SZW": f.sz_w(),
            "RSZARG": max(rep.sz_arg(), 2), "RSZRES": max(rep.sz_res(), rep.n_out()),
            "RSZIW": rep.sz_iw(), "RSZW": rep.sz_w(), "NOUT": rep.n_out(),
            "PMOFF": offs[names.index("pm")], "PHIOFF": offs[names.index("phi")]}
    src = _NEWTON_C + _ASSIGN_C + _STATE_C
    for k, v in subs.items():
        src = src.replace(f"@{k}@", str(int(v)))
    return src.replace("@REPOFF@", ", ".join(str(o) for o in offs))


def _jit_source(funcs, tag: str, extra: str = ""):
    """(C source, cached .so path) of CasADi functions plus the C code ``extra``, or None
    if JIT is off (``JSNAKE_NO_JIT=1``) or there is no gcc."""
    import hashlib
    import shutil
    if env_flag("JSNAKE_NO_JIT") or shutil.which("gcc") is None:
        return None
    try:
        cg = ca.CodeGenerator(f"jsnake_{tag}.c", {"with_header": False})
        for f in funcs:
            cg.add(f)
        src = cg.dump() + extra
    except Exception:  # noqa: BLE001 - no code generation: the VM
        return None
    h = hashlib.sha256(src.encode()).hexdigest()[:16]
    return src, _cache_dir() / f"jsnake_{tag}_{h}.so"


def _build_so(src: str, so) -> bool:
    """Compile C source to the shared library ``so`` (gcc -O1; temp file + rename, so
    concurrent processes never see a half-written library).  True on success."""
    import os
    import subprocess
    import tempfile
    try:
        so.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="jsnake-cg-") as tmpd:
            cpath = os.path.join(tmpd, "model.c")
            with open(cpath, "w") as fh:
                fh.write(src)
            tmp_so = os.path.join(tmpd, "out.so")
            subprocess.run(["gcc", "-fPIC", "-shared", "-O1", cpath, "-o", tmp_so, "-lm"],
                           check=True, capture_output=True, timeout=300)
            with open(tmp_so, "rb") as fi:
                atomic_write_bytes(so, fi.read())   # removes its temp file on failure
        return True
    except Exception:  # noqa: BLE001 - any compiler trouble: stay on the VM
        return False


def _externals(funcs, so):
    """{name: CasADi external} of ``funcs`` in library ``so``, plus "__newton__": the
    ctypes handle of its ``jsnake_newton`` (None if the library has none); None if the
    library cannot be loaded."""
    import ctypes
    try:
        out = {f.name(): ca.external(f.name(), str(so)) for f in funcs}
    except Exception:  # noqa: BLE001 - unloadable library: the VM
        return None
    try:
        lib = ctypes.CDLL(str(so))
        fn = lib.jsnake_newton
        vp = ctypes.c_void_p
        fn.argtypes = [vp, vp, ctypes.c_double, ctypes.c_int, vp, vp, vp]
        fn.restype = ctypes.c_int
        lib.jsnake_newton_work.restype = ctypes.c_int
        lib.jsnake_state_work.restype = ctypes.c_int
        sr = lib.jsnake_solve_report
        sr.argtypes = [vp, vp, ctypes.c_double, ctypes.c_int, vp, vp, vp, vp, ctypes.c_int,
                       ctypes.c_int, vp, vp]
        sr.restype = ctypes.c_int
        ra = lib.jsnake_report_assign
        ra.argtypes = [vp] * 6 + [ctypes.c_int, ctypes.c_double] + [vp] * 4
        ra.restype = ctypes.c_int
        out["__newton__"] = (lib, fn, int(lib.jsnake_state_work()), sr, ra)
    except (OSError, AttributeError):
        out["__newton__"] = None
    return out


class _Bound:
    """Zero-copy numeric calls (``Function.buffer``) of one pair of residual+Jacobian and
    report functions: ``resjac(z, p) -> (r (nz,), J (nz, nz))``, ``report(z, p) -> dict``.

    ``c_order``: ``rep`` is :func:`_report_c` (transposed outputs, so each column-major
    output is its matrix in C order): the report is then one copy of one buffer, the
    dict's arrays C-contiguous views of it (else one copy per output)."""

    def __init__(self, model, rj, rep, c_order=False):
        self.nz = model.nz
        self._z = np.zeros(model.nz)
        self._p = np.zeros(model.layout.size)
        self._r = np.zeros(model.nz)
        self._J = np.zeros(rj.sparsity_out(1).nnz())
        b, e = rj.buffer()
        b.set_arg(0, memoryview(self._z))
        b.set_arg(1, memoryview(self._p))
        b.set_res(0, memoryview(self._r))
        b.set_res(1, memoryview(self._J))
        self._rj = (b, e, rj)
        self._rep_out = []
        b2, e2 = rep.buffer()
        b2.set_arg(0, memoryview(self._z))
        b2.set_arg(1, memoryview(self._p))
        self.c_order = bool(c_order)
        sizes = [rep.sparsity_out(k).nnz() for k in range(rep.n_out())]
        self._rbuf = np.zeros(sum(sizes))
        i = 0
        for k in range(rep.n_out()):
            sp = rep.sparsity_out(k)
            n1, n2 = (sp.size2(), sp.size1()) if c_order else (sp.size1(), sp.size2())
            seg = self._rbuf[i:i + sizes[k]]
            self._rep_out.append((model.report_names[k], seg, i, i + sizes[k], n1, n2))
            b2.set_res(k, memoryview(seg))
            i += sizes[k]
        self._rep = (b2, e2, rep)

    def resjac(self, z, p):
        self._z[:] = z
        self._p[:] = p
        self._rj[1]()
        return self._r.copy(), self._J.reshape(self.nz, self.nz, order="F").copy()

    def report(self, z, p) -> dict:
        self._z[:] = z
        self._p[:] = p
        self._rep[1]()
        if self.c_order:
            buf = self._rbuf.copy()
            return {name: buf[a:b].reshape(n1, n2) for name, _seg, a, b, n1, n2
                    in self._rep_out}
        return {name: seg.reshape(n1, n2, order="F").copy()
                for name, seg, _a, _b, n1, n2 in self._rep_out}


def _report_c(model):
    """``report_c(z, p)``: the model's report with every output transposed (the same
    graph), so its column-major buffers hold the report's matrices in C order."""
    z, p = model.z_sym, model.p_sym
    outs = model.report(z, p)
    outs = outs if isinstance(outs, (list, tuple)) else [outs]
    return ca.Function("report_c", [z, p], [ca.densify(v).T for v in outs])


class _NumericFns:
    """Numeric calls of a model's residual+Jacobian and report functions (same graph) and
    of its C Newton driver, compiled to C when a compiler is available.

    A library cached in ``$JSNAKE_CACHE`` / ``~/.cache/jsnake`` is loaded at once; else
    the functions run on CasADi's VM while gcc builds the library in a background thread
    (~10-20 s per model on a 2-core machine; the calls switch over when it is ready), so
    a fresh machine (CI) never waits for the compiler.  ``JSNAKE_JIT_WAIT=1`` compiles in
    the foreground; ``JSNAKE_NO_JIT=1`` never compiles.  ``resjac_vm`` / ``report_vm``
    always run on the VM (the reference path); ``newton`` is None-returning until the
    compiled driver is loaded."""

    def __init__(self, model: ChainModel):
        import hashlib
        import threading
        tag = hashlib.sha256(repr((model.spec, model.n, model.k_contact, model.eps,
                                   model.k_limit, model.layout.size)).encode()
                             ).hexdigest()[:10]
        self.model = model
        self.nz = model.nz
        self._pending = None
        self.compiled = False
        self._thread = None
        self._last_raw = None   # info of the last compiled solve (see last_info)
        self._vm = _Bound(model, model.residual_jac, model.report)
        self.resjac_vm = self._vm.resjac
        self.report_vm = self._vm.report
        rep_c = _report_c(model)
        funcs = [model.residual_jac, rep_c]
        js = _jit_source(funcs, tag, _newton_source(model, rep_c))
        comp = None
        if js is not None:
            src, so = js
            if so.exists():
                comp = _externals(funcs, so)
            elif env_flag("JSNAKE_JIT_WAIT"):
                comp = _externals(funcs, so) if _build_so(src, so) else None
            else:
                def work():
                    if _build_so(src, so):
                        self._pending = _externals(funcs, so)
                self._thread = threading.Thread(target=work, name=f"jsnake-jit-{tag}",
                                                daemon=True)
                self._thread.start()
        self._bind(comp)

    def wait_compiled(self, timeout: float = 300.0) -> bool:
        """Block until a background compilation has finished (benchmarks); True if the
        compiled library is in use."""
        if self._thread is not None:
            self._thread.join(timeout)
        self._swap()
        return self.compiled

    def _swap(self):
        if self._pending is not None:
            comp, self._pending = self._pending, None
            self._bind(comp)

    def _bind(self, comp):
        model = self.model
        self.compiled = comp is not None
        self._fast = (_Bound(model, comp["residual_jac"], comp["report_c"], c_order=True)
                      if comp else self._vm)
        self._newton = None
        drv = comp.get("__newton__") if comp else None
        if drv is not None:
            lib, fn, nwork, sr, ra = drv
            self._nz0 = np.zeros(self.nz)
            self._np = np.zeros(model.layout.size)
            self._zo = np.zeros(self.nz)
            self._info = np.zeros(5)
            self._wk = np.zeros(nwork)
            self._sbuf = np.zeros(len(self._fast._rbuf))
            self._ptr = tuple(a.ctypes.data for a in (self._nz0, self._np, self._zo,
                                                      self._info, self._wk))
            self._sptr = self._sbuf.ctypes.data
            self._newton = (lib, fn, sr, ra)

    def _load(self, z0, p):
        """Copy the start and the parameters into the driver's buffers; their addresses,
        or None if there is no compiled driver (yet)."""
        if self._pending is not None:
            self._swap()
        if self._newton is None:
            return None
        self._nz0[:] = z0
        self._np[:] = p
        return self._ptr

    def newton(self, z0, p, tol, max_iter):
        """:meth:`ChainModel.solve` in the compiled driver: ``(z, max |residual|)``, or
        None if there is no driver (yet) or it hit a singular matrix (the caller runs the
        Python loop, which then raises as before)."""
        ptr = self._load(z0, p)
        if ptr is None:
            return None
        a, b, c, d, e = ptr
        if self._newton[1](a, b, tol, max_iter, c, d, e) != 0:
            return None
        i = self._info
        self._last_raw = i.copy()
        return self._zo.copy(), float(i[0])

    @property
    def last_info(self) -> dict:
        """Diagnostics of the last compiled solve: residual, evaluations, phase ("newton"
        or "lm"), shifts (uphill-step shifts); {} before the first one."""
        i = self._last_raw
        if i is None:
            return {}
        return {"residual": float(i[0]), "evaluations": int(i[1]),
                "phase": "newton" if i[2] == 1 else "lm", "shifts": int(i[3])}

    def _ev(self):
        """The report dict of the state buffer (C-order views of one copy)."""
        buf = self._sbuf.copy()
        return {name: buf[a:b].reshape(n1, n2) for name, _seg, a, b, n1, n2
                in self._fast._rep_out}

    def solve_report(self, z0, p, tol, max_iter, mj, S, tl_ptr, last_x_ptr):
        """``solve`` + ``report`` at the solution + the largest displacement (m) of the
        mj S body samples (offsets tl (S,) m along each segment) from last_x (mj S, 2) m,
        in one compiled call (``tl_ptr``, ``last_x_ptr``: the addresses of C-contiguous
        float64 arrays):
        ``(z, max |residual|, report dict, displacement)``, or None (no driver yet, or a
        singular matrix: the caller takes the plain path)."""
        ptr = self._load(z0, p)
        if ptr is None:
            return None
        a, b, c, d, e = ptr
        if self._newton[2](a, b, tol, max_iter, c, d, e, self._sptr, mj, S, tl_ptr,
                           last_x_ptr) != 0:
            return None
        i = self._info
        self._last_raw = i.copy()
        return self._zo.copy(), float(i[0]), self._ev(), float(i[4])

    def report_assign(self, z, P, ctx, dctx, mj, frac, outs):
        """The report at (z, P) and the compiled sample assignment into ``P`` (in
        place; ``ctx``/``dctx`` as ``jsnake_report_assign`` takes them, ``outs`` the
        addresses of its idx, s, X, ring_of buffers): ``(report dict, return code)``
        (code != 0: P's assignment slices are untouched, the caller runs numpy), or None
        without a driver."""
        if self._pending is not None:
            self._swap()
        if self._newton is None:
            return None
        self._nz0[:] = z
        rc = self._newton[3](self._ptr[0], P.ctypes.data, self._sptr,
                             self._ptr[4], ctx, dctx, mj, frac, *outs)
        return self._ev(), rc

    def resjac(self, z, p):
        if self._pending is not None:
            self._swap()
        return self._fast.resjac(z, p)

    def report(self, z, p) -> dict:
        if self._pending is not None:
            self._swap()
        return self._fast.report(z, p)
