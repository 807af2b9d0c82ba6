"""The planar environment the mechanics model sees: tube walls and checkpoint rims.

Built from a :class:`planner.problem.Problem` (its channel samples, checkpoints,
entry and gravity) or directly from a centreline (tests, in-memory channels).
Everything is SI and 2D (the x-y plane, docs/conventions.md).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from ..errors import BadInputError

#: Env -> (assign kernel, contiguous copies of its arrays, their addresses); kept out of
#: the (picklable) Env itself: addresses are per process
_KERN_BY_ENV: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class Ring:
    """A checkpoint ring in the plane: name, route arc length s (m), centre (2,), unit
    axis (2,), inner radius (m), axial thickness (m).  Its two rim points are
    ``centre +/- inner_radius * normal``."""

    name: str
    s: float
    centre: np.ndarray
    axis: np.ndarray
    inner_radius: float
    thickness: float

    @property
    def rims(self) -> np.ndarray:
        nrm = np.array([-self.axis[1], self.axis[0]])
        return np.stack([self.centre + self.inner_radius * nrm,
                         self.centre - self.inner_radius * nrm])


@dataclass(frozen=True, eq=False)
class Env:
    """Tube centreline samples (s (M,), pts (M,2), tan (M,2), nrm (M,2) left normals,
    rad (M,) inner radius, valid (M,) bool: the sample belongs to a tube (False at the
    gaps between channels)), rings, entry (x, y, heading) and the in-plane gravity
    acceleration (2,) m/s^2 (zeros if disabled)."""

    s: np.ndarray
    pts: np.ndarray
    tan: np.ndarray
    nrm: np.ndarray
    rad: np.ndarray
    valid: np.ndarray
    rings: tuple
    entry: tuple
    gravity: np.ndarray
    s_end: float

    # ------------------------------------------------------------ construction
    @classmethod
    def from_centreline(cls, points, radius, *, rings=(), entry=None, gravity=None,
                        ds: float = 5e-4) -> Env:
        """A single tube of inner ``radius`` (m, scalar or per point) around the polyline
        ``points`` (M,2) m, resampled at ``ds``; ``rings`` as (name, s) pairs or Ring;
        ``entry`` (x, y, heading) defaults to the first point and first direction."""
        pts = np.asarray(points, float)[:, :2]
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s_raw = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.arange(0.0, s_raw[-1] + 0.5 * ds, ds)
        s[-1] = min(s[-1], s_raw[-1])
        P = np.stack([np.interp(s, s_raw, pts[:, 0]), np.interp(s, s_raw, pts[:, 1])], 1)
        rad = np.interp(s, s_raw, np.broadcast_to(np.asarray(radius, float), s_raw.shape))
        return cls._finish(s, P, rad, np.ones(len(s), bool), rings, entry, gravity)

    @classmethod
    def from_problem(cls, problem) -> Env:
        """Planar environment of a 2D :class:`~planner.problem.Problem` (BadInputError if 3D)."""
        if getattr(problem, "dim", 2) != 2:
            raise BadInputError(
                f"{problem.file or problem.name}: the mechanics model is planar; this problem "
                "is 3D (dim = 3). Simulate a 2D problem or project the route into a plane.")
        s_l, p_l, r_l, v_l = [], [], [], []
        for ch in problem.channels:
            s_l.append(np.asarray(ch.s, float))
            p_l.append(np.asarray(ch.points, float)[:, :2])
            r_l.append(np.asarray(ch.radius, float))
            v = np.ones(len(ch.s), bool)
            v[-1] = False  # no piece from the last sample of a channel to the next channel
            v_l.append(v)
        if not s_l:
            raise BadInputError(f"{problem.file or problem.name}: the problem has no channel; "
                                "the mechanics model needs tube walls to predict forces.")
        s = np.concatenate(s_l)
        order = np.argsort(s, kind="stable")
        s, P = s[order], np.concatenate(p_l)[order]
        rad, valid = np.concatenate(r_l)[order], np.concatenate(v_l)[order]
        e = problem.entry
        d = np.asarray(e.direction, float)
        entry = (float(e.position[0]), float(e.position[1]), float(np.arctan2(d[1], d[0])))
        g = None if problem.gravity is None else np.asarray(problem.gravity, float)[:2]
        rings = []
        for cp in problem.checkpoints:
            ax = np.asarray(cp.axis, float)[:2]
            ax = ax / max(np.linalg.norm(ax), 1e-12)
            rings.append(Ring(cp.name, float(cp.s), np.asarray(cp.position, float)[:2], ax,
                              float(cp.inner_radius), float(getattr(cp, "thickness", 0.003))))
        return cls._finish(s, P, rad, valid, rings, entry, g)

    @classmethod
    def _finish(cls, s, P, rad, valid, rings, entry, gravity) -> Env:
        tan = np.gradient(P, axis=0)
        tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-15)
        nrm = np.stack([-tan[:, 1], tan[:, 0]], 1)
        if entry is None:
            entry = (float(P[0, 0]), float(P[0, 1]), float(np.arctan2(tan[0, 1], tan[0, 0])))
        rr = []
        for ring in rings:
            if isinstance(ring, Ring):
                rr.append(ring)
                continue
            name, sr = ring[0], float(ring[1])
            rin = float(ring[2]) if len(ring) > 2 else float(np.interp(sr, s, rad))
            thick = float(ring[3]) if len(ring) > 3 else 0.003
            c = np.array([np.interp(sr, s, P[:, 0]), np.interp(sr, s, P[:, 1])])
            i = int(np.clip(np.searchsorted(s, sr), 0, len(s) - 1))
            rr.append(Ring(str(name), sr, c, tan[i].copy(), rin, thick))
        rr.sort(key=lambda x: x.s)
        g = np.zeros(2) if gravity is None else np.asarray(gravity, float)[:2]
        env = cls(s, P, tan, nrm, rad, valid, tuple(rr), tuple(entry), g, float(s[-1]))
        d = np.diff(s)
        d = d[d > 1e-9]
        object.__setattr__(env, "_ds", float(np.min(d)) if len(d) else 1.0)
        return env

    # ------------------------------------------------------------ queries
    def assign(self, x: np.ndarray, s_guess=None, window: float = 0.012,
               reference: bool = False):
        """Nearest tube sample of each point x (N,2) m: returns (idx (N,) int, s (N,) m
        projected route arc length, lateral offset (N,) m (> 0 left), in_tube (N,) bool).

        ``s_guess`` (N,) m restricts the search to samples within ``window`` m of it (a
        global search is used where that finds nothing close).  With a guess the search
        runs in a small compiled kernel when one is available (same arithmetic, see
        ``chain.assign_kernel``); ``reference=True`` always uses numpy."""
        x = np.atleast_2d(np.asarray(x, float))
        M = len(self.pts)
        if s_guess is not None and not reference:
            out = self._assign_fast(x, s_guess, int(math.ceil(window / self._ds)))
            if out is not None:
                return out
        if s_guess is not None:
            k = int(math.ceil(window / self._ds))
            c = np.clip(np.searchsorted(self.s, np.asarray(s_guess, float)), 0, M - 1)
            cand = np.clip(c[:, None] + np.arange(-k, k + 1)[None, :], 0, M - 1)
        else:
            stride = 8
            coarse = self.pts[::stride]
            d2 = ((x[:, None, :] - coarse[None, :, :]) ** 2).sum(-1)
            c = np.argmin(d2, axis=1) * stride
            cand = np.clip(c[:, None] + np.arange(-2 * stride, 2 * stride + 1)[None, :], 0,
                           M - 1)
        d2f = ((x[:, None, :] - self.pts[cand]) ** 2).sum(-1)
        j = np.argmin(d2f, axis=1)
        idx = cand[np.arange(len(x)), j]
        if s_guess is not None:
            rel = x - self.pts[idx]
            far = (np.abs((rel * self.tan[idx]).sum(1)) > 1e-3) & self.valid[idx]
            far |= d2f[np.arange(len(x)), j] > (self.rad[idx] + 0.005) ** 2
            if far.any():
                idx[far] = self.assign(x[far])[0]
        rel = x - self.pts[idx]
        along = (rel * self.tan[idx]).sum(1)
        s = self.s[idx] + along
        lat = (rel * self.nrm[idx]).sum(1)
        return idx, s, lat, self.valid[idx] & (np.abs(along) < 2e-3)

    def _assign_fast(self, x, s_guess, k):
        """:meth:`assign` with a guess in the compiled kernel; None if there is no kernel
        or a point needs the global search (the caller then runs the numpy path)."""
        kern = _KERN_BY_ENV.get(self)
        if kern is None:
            from .chain import assign_kernel
            fn = assign_kernel()
            arrs = tuple(np.ascontiguousarray(a, dtype=dt) for a, dt in (
                (self.s, float), (self.pts, float), (self.tan, float), (self.nrm, float),
                (self.rad, float), (self.valid, np.uint8)))
            kern = (fn, arrs, tuple(a.ctypes.data for a in arrs))
            _KERN_BY_ENV[self] = kern
        fn, _keep, ptrs = kern
        if fn is None:
            return None
        n = len(x)
        x = np.ascontiguousarray(x, dtype=float)
        sg = np.ascontiguousarray(np.broadcast_to(np.asarray(s_guess, float), (n,)))
        idx = np.empty(n, np.int64)
        s = np.empty(n)
        lat = np.empty(n)
        ok = np.empty(n, np.uint8)
        if fn(n, x.ctypes.data, sg.ctypes.data, k, len(self.s), *ptrs, idx.ctypes.data,
              s.ctypes.data, lat.ctypes.data, ok.ctypes.data):
            return None
        return idx, s, lat, ok.view(bool)

    def project_s(self, x: np.ndarray) -> np.ndarray:
        """Route arc length (m) of the nearest centreline point of each x (N,2)."""
        return self.assign(np.atleast_2d(x))[1]
