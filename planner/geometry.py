"""Signed distance to the free-space boundary of a problem, in numpy and CasADi.

Free space = union(tube interiors, chamber interiors) minus obstacles (including
checkpoint rings, which are material where they are narrower than the tube: an annulus
from the ring's inner radius to ``RING_WALL`` beyond the tube wall).
A tube is the set of points within ``radius(s)`` of its centreline: a union of
swept discs around straight segments and circular arcs (helices are sampled
into segments at 2 deg), so its ends are rounded; a tapered piece is a cone
(its wall distance is (r(s) - rho) cos(atan(dr/ds))).  Signed distance is > 0 inside
free space and < 0 inside material, in m; unions take the max, subtraction the
min of the per-solid signed distances (exact where one solid is nearest, a
lower bound of the distance near seams inside the free space).

For speed (OMPL validity callbacks call this millions of times) the geometry is
compiled once per problem into a :class:`GeometryCache` (:func:`prepare`,
memoised on the problem); every function accepts a Problem or a cache and is
vectorised over points (N, 3) (2D problems may pass (N, 2)).
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-15
#: Finite-difference step for normals, m.
_FD_H = 1e-7
#: How far a checkpoint ring reaches beyond the tube wall around it, m.
RING_WALL = 0.002
#: Capsule axis sampling spacing for clearance, m (0.5 mm), refined around the minimum.
CLEARANCE_DS = 0.0005


def _pts(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if p.shape[-1] == 2:
        p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3) or (N, 2), got {p.shape}")
    return p.reshape(-1, 3)


class GeometryCache:
    """Precomputed, vectorised geometry of one problem (build with :func:`prepare`).

    Attributes (all SI): ``pieces`` (tuple of planner.problem.Primitive, the tube
    pieces in route order; indices used by :func:`nearest_piece` and
    :func:`casadi_tube_distance`), segment arrays ``seg_a``, ``seg_d`` (S, 3),
    ``seg_r0``, ``seg_dr`` (S,), arc arrays ``arc_c``, ``arc_u``, ``arc_v``, ``arc_n``
    (A, 3), ``arc_R``, ``arc_phi``, ``arc_r0``, ``arc_dr`` (A,), and index maps
    ``seg_piece`` / ``arc_piece`` into ``pieces``.
    """

    def __init__(self, problem):
        self.problem = problem
        self.pieces = tuple(problem.primitives)
        segs = [(k, p) for k, p in enumerate(self.pieces) if p.kind == "segment"]
        arcs = [(k, p) for k, p in enumerate(self.pieces) if p.kind == "arc"]
        self.seg_piece = np.array([k for k, _ in segs], dtype=int)
        self.seg_a = np.array([p.a for _, p in segs]).reshape(-1, 3)
        self.seg_d = np.array([p.b - p.a for _, p in segs]).reshape(-1, 3)
        self.seg_l2 = np.maximum((self.seg_d ** 2).sum(-1), _EPS)
        self.seg_r0 = np.array([p.r0 for _, p in segs])
        self.seg_dr = np.array([p.r1 - p.r0 for _, p in segs])
        # a tapered piece is a cone of slope k = dr/ds: the distance to its wall is
        # (r(s) - rho) cos(atan k), which keeps the signed distance 1-Lipschitz
        self.seg_cos = 1.0 / np.sqrt(1.0 + self.seg_dr ** 2 / self.seg_l2)
        self.arc_piece = np.array([k for k, _ in arcs], dtype=int)
        self.arc_c = np.array([p.center for _, p in arcs]).reshape(-1, 3)
        self.arc_u = np.array([p.u for _, p in arcs]).reshape(-1, 3)
        self.arc_v = np.array([p.v for _, p in arcs]).reshape(-1, 3)
        self.arc_n = np.cross(self.arc_u, self.arc_v).reshape(-1, 3)
        self.arc_R = np.array([p.R for _, p in arcs])
        self.arc_phi = np.array([p.phi for _, p in arcs])
        self.arc_r0 = np.array([p.r0 for _, p in arcs])
        self.arc_dr = np.array([p.r1 - p.r0 for _, p in arcs])
        self.arc_cos = 1.0 / np.sqrt(1.0 + (self.arc_dr / np.maximum(self.arc_R * self.arc_phi,
                                                                       _EPS)) ** 2)
        self.chambers = tuple(problem.chambers)
        self.obstacles = tuple(problem.obstacles)
        self.meshes = {id(ob): MeshSDF(ob.triangles, ob.name) for ob in self.obstacles
                       if ob.kind == "mesh"}
        # checkpoint rings are material only where they are narrower than the free space
        # around their centre; a ring flush with the tube wall is not modelled.  A ring is
        # an annulus reaching RING_WALL beyond the farthest tube wall around its centre
        # (not unbounded: its plane would cut every other part of the route it crosses)
        rings = []
        r_tube = max([max(p.r0, p.r1) for p in self.pieces] + [0.0])
        for cp in problem.checkpoints:
            free = float(self.signed_distance(cp.position)[0])
            if cp.inner_radius < free - 1e-6:
                off = 0.0
                if math.isfinite(cp.s):
                    on_route, _ = problem.point_at(cp.s)
                    off = float(np.linalg.norm(on_route[0] - cp.position))
                rings.append(_ring_solid(cp, max(free, r_tube + off) + RING_WALL))
        self.rings = tuple(rings)
        self.obstacles = self.obstacles + self.rings

    # ---- tubes ----------------------------------------------------------
    def piece_distances(self, p: np.ndarray):
        """Per-piece signed distance (N, P) m (radius - distance to the piece's centreline)."""
        n = p.shape[0]
        out = np.full((n, len(self.pieces)), -np.inf)
        if len(self.seg_piece):
            out[:, self.seg_piece] = self._seg_sd(p)
        if len(self.arc_piece):
            out[:, self.arc_piece] = self._arc_sd(p)
        return out

    def _seg_sd(self, p):
        rel = p[:, None, :] - self.seg_a[None, :, :]
        t = np.clip((rel * self.seg_d[None]).sum(-1) / self.seg_l2[None], 0.0, 1.0)
        q = rel - t[..., None] * self.seg_d[None]
        dist = np.sqrt((q * q).sum(-1))
        return (self.seg_r0[None] + t * self.seg_dr[None] - dist) * self.seg_cos[None]

    def _arc_sd(self, p):
        rel = p[:, None, :] - self.arc_c[None]
        x = (rel * self.arc_u[None]).sum(-1)
        y = (rel * self.arc_v[None]).sum(-1)
        z = (rel * self.arc_n[None]).sum(-1)
        ang = np.mod(np.arctan2(y, x), 2 * math.pi)
        rho = np.hypot(x, y)
        R = self.arc_R[None]
        phi = self.arc_phi[None]
        inside = ang <= phi
        d_in = np.sqrt((rho - R) ** 2 + z ** 2)
        # end points (angle 0 and phi) in local coordinates
        d0 = np.sqrt((x - R) ** 2 + y ** 2 + z ** 2)
        ex, ey = R * np.cos(phi), R * np.sin(phi)
        d1 = np.sqrt((x - ex) ** 2 + (y - ey) ** 2 + z ** 2)
        use1 = d1 < d0
        dist = np.where(inside, d_in, np.where(use1, d1, d0))
        t = np.where(inside, ang / phi, np.where(use1, 1.0, 0.0))
        return (self.arc_r0[None] + t * self.arc_dr[None] - dist) * self.arc_cos[None]

    # ---- everything -----------------------------------------------------
    def signed_distance(self, points) -> np.ndarray:
        """(N, 3) m -> (N,) m, see :func:`signed_distance`."""
        p = _pts(points)
        sd = np.full(p.shape[0], -np.inf)
        if self.pieces:
            sd = self.piece_distances(p).max(axis=1)
        for ch in self.chambers:
            sd = np.maximum(sd, -_solid_sdf(ch, p))
        for ob in self.obstacles:
            if ob.kind == "mesh":
                mesh = self.meshes[id(ob)]
                near = np.nonzero(mesh.lower_bound(p) < sd)[0]   # others cannot lower sd
                if len(near):
                    sd[near] = np.minimum(sd[near], mesh(p[near]))
            else:
                sd = np.minimum(sd, _solid_sdf(ob, p))
        return sd

    def nearest_boundary(self, points):
        p = _pts(points)
        sd = self.signed_distance(p)
        grad = np.zeros_like(p)
        for k in range(3):
            e = np.zeros(3)
            e[k] = _FD_H
            grad[:, k] = (self.signed_distance(p + e) - self.signed_distance(p - e)) / (2 * _FD_H)
        if self.problem.dim == 2:
            grad[:, 2] = 0.0
        nrm = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), _EPS)
        closest = p - sd[:, None] * nrm
        return closest, nrm, sd

    def segment_clearance(self, a, b, radius: float) -> np.ndarray:
        a = _pts(a)
        b = _pts(b)
        if a.shape[0] != b.shape[0] and 1 not in (a.shape[0], b.shape[0]):
            raise ValueError(f"segment ends a and b must have the same shape, got {a.shape} "
                             f"and {b.shape}")
        a, b = np.broadcast_arrays(a, b)
        n = a.shape[0]
        if n == 0:
            return np.zeros(0)
        L = np.linalg.norm(b - a, axis=1)
        k = max(2, int(math.ceil(float(L.max(initial=0.0)) / CLEARANCE_DS)) + 1)
        t = np.linspace(0.0, 1.0, k)
        pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
        sd = self.signed_distance(pts.reshape(-1, 3)).reshape(n, k)
        j = np.argmin(sd, axis=1)
        # refine within one sample spacing either side of the coarse minimum
        h = 1.0 / (k - 1)
        tr = np.clip(t[j][:, None] + np.linspace(-h, h, 17)[None, :], 0.0, 1.0)
        pr = a[:, None, :] + tr[..., None] * (b - a)[:, None, :]
        sdr = self.signed_distance(pr.reshape(-1, 3)).reshape(n, -1)
        return np.minimum(sd.min(axis=1), sdr.min(axis=1)) - radius

    def nearest_piece(self, points) -> np.ndarray:
        p = _pts(points)
        if not self.pieces:
            return np.full(p.shape[0], -1, dtype=int)
        return np.argmax(self.piece_distances(p), axis=1)


def _ring_solid(cp, outer_radius=math.inf):
    """The material of checkpoint ring ``cp``: an annulus from its inner radius to
    ``outer_radius`` (m), ``cp.thickness`` thick along its axis."""
    from .problem import Obstacle, _perp_reference

    z = np.asarray(cp.axis, dtype=float)
    x = _perp_reference(z)
    return Obstacle("ring", f"checkpoint {cp.name}", center=np.asarray(cp.position, dtype=float),
                    rotation=np.column_stack([x, np.cross(z, x), z]), radius=cp.inner_radius,
                    half_length=0.5 * cp.thickness, outer_radius=float(outer_radius))


def _box2(qx, qy):
    """2D box SDF from q = |p| - half extents (positive outside)."""
    ox = np.maximum(qx, 0.0)
    oy = np.maximum(qy, 0.0)
    return np.sqrt(ox * ox + oy * oy) + np.minimum(np.maximum(qx, qy), 0.0)


def _solid_sdf(s, p: np.ndarray) -> np.ndarray:
    """Signed distance of points (N, 3) to a Solid, > 0 outside the solid (m)."""
    kind = s.kind
    if kind == "sphere":
        return np.linalg.norm(p - s.center[None], axis=1) - s.radius
    if kind == "capsule":
        d = s.b - s.a
        t = np.clip(((p - s.a[None]) @ d) / max(float(d @ d), _EPS), 0.0, 1.0)
        return np.linalg.norm(p - s.a[None] - t[:, None] * d[None], axis=1) - s.radius
    if kind == "mesh":
        return MeshSDF(s.triangles, s.name)(p)
    loc = (p - s.center[None]) @ s.rotation          # local coordinates (N, 3)
    if kind == "box":
        q = np.abs(loc) - s.half_extents[None]
        o = np.maximum(q, 0.0)
        return np.sqrt((o * o).sum(1)) + np.minimum(q.max(axis=1), 0.0)
    if kind == "prism":
        return _box2(_polygon_sdf(s.polygon, loc[:, :2]), np.abs(loc[:, 2]) - s.half_length)
    rho = np.hypot(loc[:, 0], loc[:, 1])
    if kind == "cylinder":
        return _box2(rho - s.radius, np.abs(loc[:, 2]) - s.half_length)
    if kind == "ring":   # material: inner radius <= rho <= outer radius, |z| <= half thickness
        return _box2(np.maximum(s.radius - rho, rho - s.outer_radius),
                     np.abs(loc[:, 2]) - s.half_length)
    raise ValueError(f"unknown solid kind {kind!r}")


class MeshSDF:
    """Exact signed distance to a closed triangle mesh (> 0 outside).

    Brute force over all triangles, vectorised (about 0.5 us per point and triangle):
    keep meshes small (tens to a few hundred triangles) or use analytic solids (box,
    cylinder, prism, ...) for large parts.  :class:`GeometryCache` skips the mesh for
    points whose bounding-sphere lower bound cannot lower the signed distance.  The sign
    comes from the angle-weighted pseudo-normal of the nearest feature (face, edge or
    vertex; Baerentzen & Aanaes 2005), exact for closed, consistently oriented meshes.
    Construction raises ValueError for open or degenerate meshes.
    """

    def __init__(self, triangles: np.ndarray, name: str = "mesh"):
        tris = np.asarray(triangles, dtype=float)
        flat = tris.reshape(-1, 3)
        key = np.round(flat / 1e-9).astype(np.int64)         # weld repeated STL vertices
        _, vidx, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        V = flat[vidx]
        F = inv.reshape(-1, 3)
        A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        n = np.cross(B - A, C - A)
        area2 = np.linalg.norm(n, axis=1)
        if np.any(area2 < 1e-18):
            raise ValueError(f"{name}: the mesh has degenerate (zero-area) triangles")
        fn = n / area2[:, None]
        T = F.shape[0]
        edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])   # edge e of face f
        und = np.sort(edges, axis=1)                                          # at row e*T + f
        uk, e_inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
        if np.any(counts != 2):
            raise ValueError(f"{name}: the mesh is not closed ({int(np.sum(counts != 2))} edges "
                             "are not shared by exactly two triangles); a signed distance "
                             "needs a closed surface")
        en = np.zeros((len(uk), 3))
        np.add.at(en, e_inv.reshape(-1), fn[np.tile(np.arange(T), 3)])
        self.edge_normal = en[e_inv.reshape(-1)].reshape(3, T, 3)          # (3 edges, T, 3)
        vn = np.zeros((len(V), 3))
        for k in range(3):
            p0, p1, p2 = V[F[:, k]], V[F[:, (k + 1) % 3]], V[F[:, (k + 2) % 3]]
            ang = np.arccos(np.clip((_unit(p1 - p0) * _unit(p2 - p0)).sum(1), -1.0, 1.0))
            np.add.at(vn, F[:, k], ang[:, None] * fn)
        self.vert_normal = vn[F].transpose(1, 0, 2)                          # (3 verts, T, 3)
        self.A, self.B, self.C, self.fn = A, B, C, fn
        self.center = V.mean(0)
        self.radius = float(np.sqrt(((V - self.center) ** 2).sum(1)).max())

    def lower_bound(self, p):
        """(N,) m: a lower bound of the unsigned distance (bounding sphere)."""
        return np.linalg.norm(p - self.center[None], axis=1) - self.radius

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Points (N, 3) m -> signed distance (N,) m, > 0 outside."""
        p = np.asarray(p, dtype=float)
        out = np.empty(p.shape[0])
        step = max(1, 200000 // max(1, len(self.fn)))
        for i in range(0, p.shape[0], step):
            out[i:i + step] = self._eval(p[i:i + step])
        return out

    def _prep(self):
        if getattr(self, "_edges", None) is None:
            E = []
            for u, v in ((self.A, self.B), (self.B, self.C), (self.C, self.A)):
                d = v - u
                m = np.cross(self.fn, d)                 # in-plane inward edge normal
                E.append((u, d, 1.0 / np.maximum((d * d).sum(1), _EPS), m))
            self._edges = E
        return self._edges

    def _eval(self, p):
        E = self._prep()
        P = p[:, None, :]
        h = ((P - self.A[None]) * self.fn[None]).sum(-1)            # (N, T)
        inside = np.ones(h.shape, dtype=bool)
        for u, _d, _il, m in E:
            inside &= ((P - u[None]) * m[None]).sum(-1) >= 0
        best = np.where(inside, np.abs(h), np.inf)
        feat = np.where(inside, 0, -1)                              # 0 face, 1..3 edge, 4..6 vert
        for e, (u, d, il, _m) in enumerate(E):
            rel = P - u[None]
            t = np.clip((rel * d[None]).sum(-1) * il[None], 0.0, 1.0)
            w = rel - t[..., None] * d[None]
            dist = np.sqrt((w * w).sum(-1))
            better = (~inside) & (dist < best)
            best = np.where(better, dist, best)
            code = np.where(t <= 0.0, 4 + e, np.where(t >= 1.0, 4 + (e + 1) % 3, 1 + e))
            feat = np.where(better, code, feat)
        j = np.argmin(best, axis=1)
        rows = np.arange(p.shape[0])
        dmin = best[rows, j]
        f = feat[rows, j]
        # nearest point on triangle j and the pseudo-normal of its feature
        q = p - ((p - self.A[j]) * self.fn[j]).sum(1)[:, None] * self.fn[j]
        nrm = self.fn[j].copy()
        for e, (u, d, _il, _m) in enumerate(E):
            on_e = f == 1 + e
            uj, dj = u[j], d[j]
            t = np.clip(((p - uj) * dj).sum(1) * _il[j], 0.0, 1.0)
            q = np.where(on_e[:, None], uj + t[:, None] * dj, q)
            nrm = np.where(on_e[:, None], self.edge_normal[e, j], nrm)
        for e in range(3):
            on_v = f == 4 + e
            vtx = (self.A, self.B, self.C)[e][j]
            q = np.where(on_v[:, None], vtx, q)
            nrm = np.where(on_v[:, None], self.vert_normal[e, j], nrm)
        outside = ((p - q) * nrm).sum(1) >= 0
        return np.where(outside, dmin, -dmin)


def _unit(a):
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)


def _mesh_sdf(tris: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Signed distance to a closed triangle mesh (> 0 outside), reference implementation.

    Brute force over all triangles with the sign from the generalised winding number
    (Van Oosterom & Strackee solid angles); used to test :class:`MeshSDF`.
    """
    A, B, C = tris[:, 0], tris[:, 1], tris[:, 2]
    n = _unit(np.cross(B - A, C - A))
    rel = p[:, None, :] - A[None]
    h = (rel * n[None]).sum(-1)                                   # (N, T)
    proj = p[:, None, :] - h[..., None] * n[None]
    inside = np.ones(h.shape, dtype=bool)
    for u, v in ((A, B), (B, C), (C, A)):
        inside &= (np.cross(v - u, proj - u[None]) * n[None]).sum(-1) >= 0
    d_face = np.where(inside, np.abs(h), np.inf)
    d_edge = np.minimum(np.minimum(_seg_dist(p, A, B), _seg_dist(p, B, C)), _seg_dist(p, C, A))
    dist = np.minimum(d_face, d_edge).min(axis=1)
    a = A[None] - p[:, None]
    b = B[None] - p[:, None]
    c = C[None] - p[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = (a * np.cross(b, c)).sum(-1)
    den = (la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb)
    w = np.arctan2(num, den).sum(axis=1) / (2 * math.pi)
    return np.where(np.abs(w) > 0.5, -dist, dist)


def _polygon_sdf(poly: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed distance (N,) from 2D points q (N, 2) to a simple polygon (P, 2), > 0 outside."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    d = b - a
    rel = q[:, None, :] - a[None]
    t = np.clip((rel * d[None]).sum(-1) / np.maximum((d * d).sum(-1), _EPS)[None], 0.0, 1.0)
    w = rel - t[..., None] * d[None]
    dist = np.sqrt((w * w).sum(-1)).min(axis=1)
    # even-odd crossing test along +x
    ya, yb = a[None, :, 1], b[None, :, 1]
    qy, qx = q[:, None, 1], q[:, None, 0]
    cross = (ya > qy) != (yb > qy)
    xint = a[None, :, 0] + (qy - ya) * d[None, :, 0] / np.where(yb != ya, yb - ya, 1.0)
    inside = (np.sum(cross & (qx < xint), axis=1) % 2) == 1
    return np.where(inside, -dist, dist)


def _seg_dist(p, a, b):
    """Distances (N, T) from points (N, 3) to segments a-b (T, 3)."""
    d = b - a
    rel = p[:, None, :] - a[None]
    t = np.clip((rel * d[None]).sum(-1) / np.maximum((d * d).sum(-1), _EPS)[None], 0.0, 1.0)
    q = rel - t[..., None] * d[None]
    return np.sqrt((q * q).sum(-1))


def prepare(problem) -> GeometryCache:
    """Build (and memoise on the problem) the :class:`GeometryCache` of ``problem``."""
    if isinstance(problem, GeometryCache):
        return problem
    cache = problem._cache.get("geometry")
    if cache is None:
        cache = GeometryCache(problem)
        problem._cache["geometry"] = cache
    return cache


def signed_distance(problem, points) -> np.ndarray:
    """Signed distance to the free-space boundary.

    problem : Problem or GeometryCache.  points : (N, 3) (or (3,), or (N, 2) in 2D) m.
    Returns (N,) m: > 0 inside free space (distance to the nearest wall), < 0 in material.
    """
    return prepare(problem).signed_distance(points)


def nearest_boundary(problem, points):
    """Nearest wall point and contact normal for each point.

    Returns ``closest (N, 3) m, normal (N, 3) unit (pointing into free space, i.e. the
    direction of increasing signed distance; a contact force from the wall on the body
    acts along it), dist (N,) m`` (the signed distance).  ``closest = p - dist * normal``.
    The normal is the central-difference gradient of :func:`signed_distance` (step 1e-7 m),
    normalised; it is the zero vector where that gradient vanishes (exactly on a tube's
    centreline, the medial axis), far from any contact.
    """
    return prepare(problem).nearest_boundary(points)


def segment_clearance(problem, a, b, radius: float) -> np.ndarray:
    """Clearance of capsules: min over each axis a[i]-b[i] ((n, 3) m) of signed distance - radius.

    Sampled at <= 0.5 mm along each axis and refined (17 samples within one spacing either
    side of the coarse minimum).  Signed distance is 1-Lipschitz, so the result
    overestimates the exact minimum by at most half the coarse spacing (<= 0.25 mm) in
    general, and by at most about 0.03 mm when the exact minimum lies within one spacing
    of the coarse minimum (a single dip along the axis, the usual case).  Returns (n,) m;
    < 0 means the capsule of ``radius`` m penetrates a wall.
    """
    return prepare(problem).segment_clearance(a, b, radius)


def chain_clearance(problem, points, radius: float) -> np.ndarray:
    """(n+1, 3) m chain points -> (n,) m clearance of each consecutive-point capsule."""
    p = _pts(points)
    return prepare(problem).segment_clearance(p[:-1], p[1:], radius)


def nearest_piece(problem, points) -> np.ndarray:
    """(N, 3) m -> (N,) int: index into ``prepare(problem).pieces`` (= ``problem.primitives``)
    of the tube piece whose swept disc is deepest around each point (-1 without tubes)."""
    return prepare(problem).nearest_piece(points)


def casadi_tube_distance(problem, p, piece_index: int):
    """CasADi expression: signed distance of ``p`` (3x1 SX/MX, m) to tube piece ``piece_index``.

    The piece is extended beyond its ends (a straight piece becomes an infinite
    cylinder, an arc a full torus), which makes the expression smooth everywhere
    except exactly on the centreline/torus axis, regularised there by adding
    (1e-9 m)^2 under the square roots.  Where the projection of ``p`` falls inside
    the piece it equals the numpy :func:`signed_distance` of that piece alone to
    ~1e-12 m.  Radius tapers are linear in the (clamped) projection parameter, and the
    distance to a tapered (conical) wall is scaled by cos(atan(dr/ds)) as in numpy.
    Fixed assignment, re-assigned with :func:`nearest_piece` between solves
    (shared/notes/casadi-nlp.md).
    """
    import casadi as ca

    cache = prepare(problem)
    if not 0 <= piece_index < len(cache.pieces):
        raise IndexError(f"piece_index {piece_index} out of range 0..{len(cache.pieces) - 1}")
    pr = cache.pieces[piece_index]
    eps2 = 1e-18
    if pr.kind == "segment":
        a = ca.DM(pr.a.tolist())
        d = pr.b - pr.a
        L2 = float(d @ d)
        dd = ca.DM(d.tolist())
        rel = p - a
        t = ca.dot(rel, dd) / L2
        q = rel - t * dd
        dist = ca.sqrt(ca.dot(q, q) + eps2)
    else:
        c = ca.DM(pr.center.tolist())
        rel = p - c
        x = ca.dot(rel, ca.DM(pr.u.tolist()))
        y = ca.dot(rel, ca.DM(pr.v.tolist()))
        z = ca.dot(rel, ca.DM(np.cross(pr.u, pr.v).tolist()))
        rho = ca.sqrt(x * x + y * y + eps2)
        dist = ca.sqrt((rho - pr.R) ** 2 + z * z + eps2)
        # angle from the arc's start in (phi/2 - pi, phi/2 + pi]: measured from the arc's
        # midpoint, so arcs beyond 180 deg do not wrap to negative angles
        cm, sm = math.cos(0.5 * pr.phi), math.sin(0.5 * pr.phi)
        t = (0.5 * pr.phi + ca.atan2(y * cm - x * sm, x * cm + y * sm)) / pr.phi
    if pr.r1 == pr.r0:
        return pr.r0 - dist
    radius = pr.r0 + ca.fmin(ca.fmax(t, 0.0), 1.0) * (pr.r1 - pr.r0)
    cosa = 1.0 / math.sqrt(1.0 + ((pr.r1 - pr.r0) / pr.length) ** 2)    # cone wall (taper)
    return (radius - dist) * cosa
