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
                ("weight", 2)]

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

    def solve(self, z0: np.ndarray, p: np.ndarray, tol: float = 1e-9, max_iter: int = 80):
        """Damped Newton on the equilibrium equations from ``z0`` (numeric, same graph).

        Returns ``(z (n+2,), max |residual|)``; the residual's units are N m (joint
        moments) and N (tendon tensions)."""
        num = self._numeric()
        z = np.array(z0, float)
        r, J = num.resjac(z, p)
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
            r, J = num.resjac(z, p)
            nr = float(np.max(np.abs(r)))
            if np.isfinite(nr) and nr < best[1]:
                best = (z.copy(), nr)
        if best[1] < tol:
            return best
        # 2) Levenberg-Marquardt from the best iterate (monotone in the 2-norm, robust)
        z, nr = best
        r, J = num.resjac(z, p)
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
                rt, Jt = num.resjac(zt, p)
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

    def evaluate(self, z: np.ndarray, p: np.ndarray) -> dict:
        """Geometry and contact forces at ``z`` (numpy arrays, SI; see ``report_names``)."""
        return self._numeric().report(z, p)


def _cache_dir():
    import os
    from pathlib import Path
    d = os.environ.get("JSNAKE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "jsnake")
    return Path(d)


def _jit_source(funcs, tag: str):
    """(C source, cached .so path) of CasADi functions, or None if JIT is off
    (``JSNAKE_NO_JIT=1``) or there is no gcc."""
    import hashlib
    import os
    import shutil
    if os.environ.get("JSNAKE_NO_JIT") or shutil.which("gcc") is None:
        return None
    try:
        cg = ca.CodeGenerator(f"jsnake_{tag}.c", {"with_header": False})
        for f in funcs:
            cg.add(f)
        src = cg.dump()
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
    try:
        return {f.name(): ca.external(f.name(), str(so)) for f in funcs}
    except Exception:  # noqa: BLE001 - unloadable library: the VM
        return None


class _NumericFns:
    """Zero-copy numeric calls (``Function.buffer``) of a model's residual+Jacobian and
    report functions (same graph), compiled to C when a compiler is available.

    A library cached in ``$JSNAKE_CACHE`` / ``~/.cache/jsnake`` is loaded at once; else
    the functions run on CasADi's VM while gcc builds the library in a background thread
    (~10-20 s per model on a 2-core machine; the calls switch over when it is ready), so
    a fresh machine (CI) never waits for the compiler.  ``JSNAKE_JIT_WAIT=1`` compiles in
    the foreground; ``JSNAKE_NO_JIT=1`` never compiles."""

    def __init__(self, model: ChainModel):
        import hashlib
        import os
        import threading
        tag = hashlib.sha256(repr((model.spec, model.n, model.k_contact, model.eps,
                                   model.k_limit, model.layout.size)).encode()
                             ).hexdigest()[:10]
        self.model = model
        self.nz = model.nz
        self.np_ = model.layout.size
        self._z = np.zeros(self.nz)
        self._p = np.zeros(self.np_)
        self._r = np.zeros(self.nz)
        self._pending = None
        self.compiled = False
        self._thread = None
        funcs = [model.residual_jac, model.report]
        js = _jit_source(funcs, tag)
        comp = None
        if js is not None:
            src, so = js
            if so.exists():
                comp = _externals(funcs, so)
            elif os.environ.get("JSNAKE_JIT_WAIT"):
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
        rj = comp["residual_jac"] if comp else model.residual_jac
        rep = comp["report"] if comp else model.report
        jsp = rj.sparsity_out(1)
        self._J = np.zeros(jsp.nnz())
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
        for k in range(rep.n_out()):
            sp = rep.sparsity_out(k)
            arr = np.zeros(sp.nnz())
            self._rep_out.append((model.report_names[k], arr, sp.size1(), sp.size2(),
                                  sp.is_dense()))
            b2.set_res(k, memoryview(arr))
        self._rep = (b2, e2, rep)

    def resjac(self, z, p):
        if self._pending is not None:
            self._swap()
        self._z[:] = z
        self._p[:] = p
        self._rj[1]()
        return self._r.copy(), self._J.reshape(self.nz, self.nz, order="F").copy()

    def report(self, z, p) -> dict:
        if self._pending is not None:
            self._swap()
        self._z[:] = z
        self._p[:] = p
        self._rep[1]()
        return {name: arr.reshape(n1, n2, order="F").copy()
                for name, arr, n1, n2, _d in self._rep_out}
