"""Problem files: load, validate and represent a planning problem.

A problem file (TOML, ``format = "jsnake-problem/1"``, mm and degrees; see
``docs/problem-format.md``) describes the workspace a JammingSnake robot must
traverse: channel tubes along a centreline, open chambers, obstacles,
force-sensor checkpoints, the entry pose, the goal and the bend mode.  The
loader turns it into a frozen :class:`Problem` in SI units (m, rad) or raises
:class:`~planner.errors.ProblemFileError` with one message naming the file, the
field path (``channel[1].pieces[0].radius_mm``), what was found and what was
expected.  Conversions mm/deg -> m/rad happen here only (via ``planner.units``).

Route arc length ``s`` runs from the entry (``s = 0``) through the channels in
file order (joined by straight connectors where they do not meet) to the goal.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import units
from .errors import ProblemFileError
from .robot import RobotSpec, _is_number, _show

FORMAT = "jsnake-problem/1"
#: Package-relative name of the JSON Schema of problem files (see :func:`schema`).
SCHEMA_RESOURCE = "schema/problem.schema.json"
#: Default centreline sample spacing, m.
SAMPLE_DS = 0.0005
#: Largest length or coordinate a file may give, mm (10 m: keeps sampling bounded).
MAX_MM = 10000.0
#: Largest robot.segment_count a problem file may ask for.
MAX_SEGMENTS = 1000
#: Largest problem file the loader reads, bytes.
MAX_FILE_BYTES = 10_000_000
#: Largest mesh file the loader reads, bytes (ASCII STL: roughly 40000 triangles).
MAX_MESH_BYTES = 10_000_000
_EPS = 1e-12


# ============================================================================ data classes
@dataclass(frozen=True, eq=False)
class Entry:
    """Entry pose of the robot (docs/conventions.md, "Frames").

    position : (3,) m, the proximal pole of path slot 0.
    direction : (3,) unit, the initial segment axis ``d``.
    reference : (3,) unit, ``u`` perpendicular to ``d`` (azimuth zero, tendon 1);
        in 2D ``u = z x d`` (the left-hand normal).
    """

    position: np.ndarray
    direction: np.ndarray
    reference: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) base frame, columns (e1 = u, e2 = d x u, e3 = d)."""
        return np.column_stack([self.reference, np.cross(self.direction, self.reference),
                                self.direction])


@dataclass(frozen=True, eq=False)
class Primitive:
    """A geometric primitive of a tube centreline, used by :mod:`planner.geometry`.

    kind : "segment" (straight, from ``a`` to ``b``) or "arc" (centre ``center``,
        in-plane unit axes ``u`` (towards the arc start) and ``v``, plane normal
        ``n = u x v``, radius ``R``, swept angle ``phi`` > 0 from ``u`` towards ``v``).
    r0, r1 : tube inner radius at the start and end (linear in between), m.
    s0, s1 : route arc length at the start and end, m.
    label : field path of the piece it came from (``channel[0].pieces[1]``).
    channel, piece : indices of that piece.
    """

    kind: str
    r0: float
    r1: float
    s0: float
    s1: float
    label: str
    channel: int
    piece: int
    a: np.ndarray | None = None
    b: np.ndarray | None = None
    center: np.ndarray | None = None
    u: np.ndarray | None = None
    v: np.ndarray | None = None
    R: float = 0.0
    phi: float = 0.0

    @property
    def length(self) -> float:
        return self.s1 - self.s0

    def at(self, t):
        """Points (K, 3), unit tangents (K, 3) and radii (K,) at fractions t (K,) in [0, 1]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        rad = self.r0 + t * (self.r1 - self.r0)
        if self.kind == "segment":
            d = self.b - self.a
            L = np.linalg.norm(d)
            pts = self.a[None, :] + t[:, None] * d[None, :]
            tan = np.broadcast_to(d / max(L, _EPS), pts.shape).copy()
            return pts, tan, rad
        ang = t * self.phi
        c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
        pts = self.center[None, :] + self.R * (c * self.u[None, :] + s * self.v[None, :])
        tan = -s * self.u[None, :] + c * self.v[None, :]
        return pts, tan, rad


@dataclass(frozen=True, eq=False)
class Piece:
    """One piece of a channel centreline as written in the file (SI).

    kind : "straight" | "arc" | "helix" | "polyline".
    s0, s1 : route arc length (m) at the start and end of the piece.
    params : the piece's parameters in SI (e.g. ``{"radius": 0.086, "angle": 1.396}``).
    """

    kind: str
    s0: float
    s1: float
    params: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Channel:
    """A tube of (possibly varying) inner radius around a sampled centreline.

    The free space of a channel is the set of points within ``radius(s)`` of
    the centreline (a swept disc/sphere: the ends are rounded).

    name : str.
    s : (M,) m, route arc length of each sample (continues from the previous channel).
    points : (M, 3) m, centreline samples.
    tangents : (M, 3) unit tangents.
    radius : (M,) m, inner radius at each sample.
    pieces : tuple[Piece], the pieces as written.
    primitives : tuple[Primitive], exact segments/arcs (helices are sampled) for geometry.
    """

    name: str
    s: np.ndarray
    points: np.ndarray
    tangents: np.ndarray
    radius: np.ndarray
    pieces: tuple = ()
    primitives: tuple = ()

    @property
    def length(self) -> float:
        """Centreline length, m."""
        return float(self.s[-1] - self.s[0])


@dataclass(frozen=True, eq=False)
class Solid:
    """A simple solid used as a chamber (free space) or an obstacle (material).

    kind : "sphere" | "box" | "cylinder" | "capsule" | "prism" | "mesh" | "ring".
    name : str.
    center : (3,) m (sphere, box, cylinder, ring centre).
    rotation : (3, 3), columns = the solid's local x, y, z axes in the world.
    radius : m (sphere, cylinder, capsule; ring: inner radius).
    half_extents : (3,) m (box half sizes along local x, y, z).
    half_length : m (cylinder half length along local z; ring half thickness).
    a, b : (3,) m, capsule axis end points.
    triangles : (T, 3, 3) m, mesh triangles (a closed surface).
    polygon : (P, 2) m, prism outline in the local x-y plane (the prism spans
        ``center +- half_length`` along local z).
    source : the mesh file path, for messages.
    outer_radius : m, ring only: the annulus is material from ``radius`` to
        ``outer_radius`` (a little beyond the tube wall; ``inf`` = unbounded).
    """

    kind: str
    name: str = ""
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    radius: float = 0.0
    half_extents: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half_length: float = 0.0
    a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    triangles: np.ndarray | None = None
    polygon: np.ndarray | None = None
    source: str | None = None
    outer_radius: float = math.inf


class Chamber(Solid):
    """An open chamber: its interior is free space."""


class Obstacle(Solid):
    """An obstacle: its interior is removed from the free space."""


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A force-sensor ring the robot passes through (paper Sec. V-B).

    name : "bottom" | "middle" | "top" | any.
    position : (3,) m, ring centre.
    axis : (3,) unit, ring axis (the route tangent there).
    inner_radius : m.
    s : route arc length of the ring centre, m (nan if the ring is off-route).
    thickness : axial thickness of the ring, m.  The ring is material: where it is
        narrower than the tube it narrows the free space.
    """

    name: str
    position: np.ndarray
    axis: np.ndarray
    inner_radius: float
    s: float
    thickness: float = 0.003


@dataclass(frozen=True, eq=False)
class Goal:
    """Tip target: position (3,) m, tolerance m, optional approach (3,) unit direction."""

    position: np.ndarray
    tolerance: float
    approach: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Problem:
    """A validated planning problem in SI units.

    name, file (path as given or None), sha256 (hex digest of the file bytes),
    dim (2 or 3), robot (RobotSpec), bend_mode ("gentle"|"sharp"), margin (m,
    required clearance between body surface and any wall), gravity ((3,) m/s^2
    or None), entry (Entry), channels (tuple[Channel]), chambers
    (tuple[Chamber]), obstacles (tuple[Obstacle], checkpoint rings not
    included: see ``checkpoints``), checkpoints (tuple[Checkpoint]), goal
    (Goal), paper (dict or None), description, reference (the ``[reference]``
    bends, rad: 2D signed (n,), 3D bend vectors (n, 2); or None).
    ``route`` is the full reference route ``(s (M,), points (M, 3), tangents (M, 3))``.
    """

    name: str
    file: str | None
    sha256: str
    dim: int
    robot: RobotSpec
    bend_mode: str
    margin: float
    gravity: np.ndarray | None
    entry: Entry
    channels: tuple
    chambers: tuple
    obstacles: tuple
    checkpoints: tuple
    goal: Goal
    paper: dict | None = None
    description: str = ""
    reference: np.ndarray | None = None
    route: tuple = field(default=(), repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def bend_limit(self) -> float:
        """Joint bend limit of this problem's bend mode, rad (10 deg gentle, 15 deg sharp)."""
        return self.robot.bend_limit(self.bend_mode)

    @property
    def route_length(self) -> float:
        """Length of the reference route from the entry to the goal, m."""
        return float(self.route[0][-1])

    @property
    def primitives(self) -> tuple:
        """All tube primitives of all channels, in route order (geometry piece indices)."""
        return tuple(p for ch in self.channels for p in ch.primitives)

    def centreline(self, ds: float = SAMPLE_DS):
        """The reference route from the entry to the goal, resampled at spacing <= ``ds`` (m).

        Returns ``(s (M,), points (M, 3), tangents (M, 3))`` in m: the channels in
        file order, joined by straight lines where they do not meet, then a straight
        line to the goal if the goal is not at the end of the last channel.
        """
        s, pts, tan = self.route
        n = max(2, int(math.ceil(s[-1] / ds)) + 1)
        si = np.linspace(0.0, s[-1], n)
        return si, _interp_rows(si, s, pts), _normalise(_interp_rows(si, s, tan))

    def point_at(self, s_query):
        """Route points (K, 3) m and unit tangents (K, 3) at arc lengths s_query (K,) m."""
        s, pts, tan = self.route
        q = np.clip(np.atleast_1d(np.asarray(s_query, dtype=float)), 0.0, s[-1])
        return _interp_rows(q, s, pts), _normalise(_interp_rows(q, s, tan))

    def reference_bends(self) -> np.ndarray:
        """Per-slot designed bends, rad.

        2D: signed bends (n,) (> 0 = left turn, docs/conventions.md).  3D: bend
        vectors (n, 2), ``b = theta (cos gamma, sin gamma)`` in each proximal
        segment frame.  From the file's ``[reference]`` table if present (the
        paper channels), otherwise the route discretised into the robot's
        segments: successive on-axis joint points on the route one segment length
        apart (rolling-cap gaps ignored), bend = angle between successive chords.
        """
        if self.reference is not None:
            return np.array(self.reference, dtype=float)
        key = "reference_bends"
        if key not in self._cache:
            self._cache[key] = _discretise_route(self)
        return np.array(self._cache[key])


# ============================================================================ validation helpers
_REQUIRED = object()
#: What-to-do sentence of a message that has no more specific advice.
_FIX_HINT = "Fix that field in the file (the format is described in docs/problem-format.md)."


class _Ctx:
    def __init__(self, file: str | None, base_dir: Path | None):
        self.file = file
        self.name = file or "problem"
        self.base_dir = base_dir
        self.dim = 3

    def fail(self, path: str, found, expected: str, hint: str = ""):
        msg = f"{self.name}: field '{path}' is {found}, expected {expected}. "
        msg += hint or _FIX_HINT
        raise ProblemFileError(msg, file=self.file, field=path)

    def fail_msg(self, path: str, msg: str):
        raise ProblemFileError(f"{self.name}: field '{path}': {msg}", file=self.file, field=path)


def _join(path: str, key) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


class _Table:
    """A TOML table being validated: typed getters, unknown-key detection."""

    def __init__(self, ctx: _Ctx, data, path: str, known: tuple[str, ...]):
        if not isinstance(data, dict):
            ctx.fail(path, _show(data), "a table")
        self.ctx, self.data, self.path, self.known = ctx, data, path, known
        for key in data:
            if key not in known:
                close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
                hint = f" Did you mean '{close[0]}'?" if close else ""
                raise ProblemFileError(
                    f"{ctx.name}: unknown field '{_join(path, key)}'.{hint} Known fields here: "
                    f"{', '.join(known)}.", file=ctx.file, field=_join(path, key))

    def has(self, key: str) -> bool:
        return key in self.data

    def p(self, key) -> str:
        return _join(self.path, key)

    def raw(self, key, default=_REQUIRED, expected="a value"):
        if key not in self.data:
            if default is _REQUIRED:
                raise ProblemFileError(
                    f"{self.ctx.name}: missing field '{self.p(key)}' (expected {expected}).",
                    file=self.ctx.file, field=self.p(key))
            return default
        return self.data[key]

    def num(self, key, default=_REQUIRED, *, positive=False, nonneg=False, lo=None, hi=None,
            unit=""):
        if unit.startswith("mm") and hi is None:
            hi = MAX_MM                      # keeps sampling bounded (10 m)
            if lo is None and not (positive or nonneg):
                lo = -MAX_MM
        if positive:
            exp = "a positive number" + (f" up to {hi:g}" if hi is not None else "")
        elif nonneg:
            exp = "a number >= 0" + (f" and <= {hi:g}" if hi is not None else "")
        elif lo is not None and hi is not None:
            exp = f"a number between {lo:g} and {hi:g}"
        else:
            exp = "a number"
        if unit:
            exp += f" ({unit})"
        v = self.raw(key, default, exp)
        if v is default and default is not _REQUIRED:
            return v
        if not _is_number(v):
            self.ctx.fail(self.p(key), _show(v), exp)
        if (positive and not v > 0) or (nonneg and v < 0) or (lo is not None and v < lo) or (
                hi is not None and v > hi):
            self.ctx.fail(self.p(key), f"{v!r}", exp)
        return float(v)

    def int_(self, key, default=_REQUIRED, *, choices=None):
        exp = "an integer" + (f" ({' or '.join(map(str, choices))})" if choices else "")
        v = self.raw(key, default, exp)
        if v is default and default is not _REQUIRED:
            return v
        if isinstance(v, bool) or not isinstance(v, int) or (choices and v not in choices):
            self.ctx.fail(self.p(key), _show(v), exp)
        return int(v)

    def str_(self, key, default=_REQUIRED, *, choices=None):
        exp = ("one of " + ", ".join(f'"{c}"' for c in choices)) if choices else "a string"
        v = self.raw(key, default, exp)
        if v is default and default is not _REQUIRED:
            return v
        if not isinstance(v, str) or (choices and v not in choices):
            self.ctx.fail(self.p(key), _show(v), exp)
        return v

    def bool_(self, key, default=_REQUIRED):
        v = self.raw(key, default, "true or false")
        if not isinstance(v, bool):
            self.ctx.fail(self.p(key), _show(v), "true or false")
        return v

    def vec(self, key, default=_REQUIRED, *, unit=False, mm=True):
        """A position (mm -> m) or a direction (unit=True, normalised) as a (3,) array."""
        found = self.raw(key, default, _vec_expected(self.ctx, unit, mm))
        return _vec(self.ctx, self.p(key), found, unit=unit, mm=mm, default=default)

    def table(self, key, known, default=_REQUIRED):
        v = self.raw(key, default, "a table")
        if v is default and default is not _REQUIRED:
            return None
        return _Table(self.ctx, v, self.p(key), known)

    def array_of_tables(self, key, default=_REQUIRED, *, min_len=0):
        v = self.raw(key, default, "an array of tables")
        if v is default and default is not _REQUIRED:
            return []
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            self.ctx.fail(self.p(key), _show(v), "an array of tables ([[" + key + "]])")
        if len(v) < min_len:
            self.ctx.fail(self.p(key), f"an array of {len(v)} tables",
                          f"at least {min_len}")
        return v


def _vec_expected(ctx, unit, mm=True):
    n = "2 or 3" if ctx.dim == 2 else "3"
    what = "a direction" if unit else "a position in mm" if mm else "a vector in m/s^2"
    extra = " with z = 0" if ctx.dim == 2 else ""
    return f"{what}: an array of {n} numbers{extra}"


def _vec(ctx, path, v, *, unit=False, mm=True, default=_REQUIRED):
    if v is default and default is not _REQUIRED:
        return v
    exp = _vec_expected(ctx, unit, mm)
    ok_len = (2, 3) if ctx.dim == 2 else (3,)
    if (not isinstance(v, list) or len(v) not in ok_len or not all(
            _is_number(x) and abs(x) <= MAX_MM for x in v)):
        ctx.fail(path, _show(v), exp + (f" (each within +-{MAX_MM:g})" if mm and not unit
                                         else ""))
    a = np.zeros(3)
    a[:len(v)] = [float(x) for x in v]
    if ctx.dim == 2 and a[2] != 0.0:
        ctx.fail(path, _show(v), exp, "This is a 2D problem (dim = 2): everything lies in z = 0.")
    if unit:
        n = np.linalg.norm(a)
        if n < 1e-12:
            ctx.fail(path, _show(v), "a non-zero direction")
        return a / n
    return units.mm_to_m(a) if mm else a


def _normalise(a):
    a = np.asarray(a, dtype=float)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.maximum(n, _EPS)


def _interp_rows(x, xp, fp):
    return np.stack([np.interp(x, xp, fp[:, j]) for j in range(fp.shape[1])], axis=-1)


def _perp_reference(d):
    """A unit vector perpendicular to unit d (deterministic)."""
    trial = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = trial - (trial @ d) * d
    return u / np.linalg.norm(u)


def _rotate(vec, axis, angle):
    """Rodrigues rotation of vec (3,) about unit axis by angle (rad)."""
    c, s = math.cos(angle), math.sin(angle)
    return vec * c + np.cross(axis, vec) * s + axis * (axis @ vec) * (1 - c)


def _transport(u, t_new):
    """Parallel-transport a reference normal onto the plane perpendicular to t_new."""
    u = u - (u @ t_new) * t_new
    n = np.linalg.norm(u)
    return u / n if n > 1e-9 else _perp_reference(t_new)


# ============================================================================ channel building
_PIECE_KEYS = {
    "straight": ("kind", "length_mm", "inner_diameter_mm", "end_inner_diameter_mm"),
    "arc": ("kind", "radius_mm", "angle_deg", "turn", "direction_deg", "inner_diameter_mm",
            "end_inner_diameter_mm"),
    "helix": ("kind", "radius_mm", "pitch_mm", "angle_deg", "direction_deg", "handedness",
              "inner_diameter_mm", "end_inner_diameter_mm"),
    "polyline": ("kind", "points_mm", "corner_radius_mm", "inner_diameters_mm",
                 "inner_diameter_mm"),
}
_CHANNEL_KEYS = ("name", "inner_diameter_mm", "start_mm", "direction", "reference", "pieces")


class _State:
    """Running frame while building a channel: position p, tangent t, reference u, radius."""

    def __init__(self, p, t, u, radius, s):
        self.p, self.t, self.u, self.radius, self.s = p, t, u, radius, s


def _check_diameter(ctx, path, diameter_m, robot: RobotSpec):
    if diameter_m < robot.diameter - 1e-12:
        ctx.fail(path, f"{units.m_to_mm(diameter_m):g} mm",
                 f"at least the robot diameter {units.m_to_mm(robot.diameter):g} mm "
                 "(robot.diameter_mm)",
                 "The robot cannot enter a channel narrower than its body: widen the channel "
                 "or set a smaller [robot] diameter_mm.")


def _piece_radii(ctx, tb: _Table, st: _State, robot):
    """(start, end) inner radius of a piece, m: ``inner_diameter_mm`` (default: the
    current radius) and ``end_inner_diameter_mm`` (default: the start)."""
    r = st.radius
    radii = []
    for key in ("inner_diameter_mm", "end_inner_diameter_mm"):
        if tb.has(key):
            d = units.mm_to_m(tb.num(key, positive=True, unit="mm"))
            _check_diameter(ctx, tb.p(key), d, robot)
            r = 0.5 * d
        radii.append(r)
    return radii[0], radii[1]


def _check_fold(ctx, path, given, curvature_radius, tube_radius):
    """A centreline bent tighter than the tube's inner radius folds the tube onto itself."""
    if curvature_radius < tube_radius - 1e-12:
        ctx.fail(path, f"{units.m_to_mm(given):g} mm",
                 "a centreline radius of curvature of at least the tube's inner radius "
                 f"{units.m_to_mm(tube_radius):g} mm (this piece curves with radius "
                 f"{units.m_to_mm(curvature_radius):.3g} mm)",
                 "A tighter centreline folds the tube onto itself: make the piece wider "
                 "or the tube narrower.")


def _turn_vector(ctx, tb: _Table, st: _State):
    """Unit vector (perpendicular to the tangent) the arc/helix turns towards."""
    if tb.has("turn") and tb.has("direction_deg"):
        ctx.fail_msg(tb.p("turn"), "give either 'turn' or 'direction_deg', not both.")
    if tb.has("turn"):
        turn = tb.str_("turn", choices=("left", "right"))
        gamma = 0.0 if turn == "left" else math.pi
    elif tb.has("direction_deg"):
        gdeg = tb.num("direction_deg", unit="deg, azimuth about the tangent from the reference")
        if ctx.dim == 2 and not (math.isclose(gdeg % 360.0, 0.0, abs_tol=1e-9) or
                                 math.isclose(gdeg % 360.0, 180.0, abs_tol=1e-9)):
            ctx.fail(tb.p("direction_deg"), f"{gdeg!r}",
                     "0 (left) or 180 (right) in a 2D problem", "Or use turn = \"left\".")
        gamma = units.deg_to_rad(gdeg)
    else:
        ctx.fail_msg(tb.path, "missing the turn direction: give turn = \"left\"|\"right\""
                     + (" or direction_deg (azimuth about the tangent, 0 = the reference "
                        "direction)" if ctx.dim == 3 else "") + ".")
    w = np.cross(st.t, st.u)
    m = math.cos(gamma) * st.u + math.sin(gamma) * w
    if ctx.dim == 2:
        m[2] = 0.0            # sin(pi) round-off would lift a 2D arc out of z = 0
    return m / np.linalg.norm(m)


def _add_segment(prims, st: _State, end, r1, label, ci, pi):
    L = float(np.linalg.norm(end - st.p))
    if L < 1e-12:
        st.radius = r1
        return
    prims.append(Primitive("segment", st.radius, r1, st.s, st.s + L, label, ci, pi,
                           a=st.p.copy(), b=end.copy()))
    t_new = (end - st.p) / L
    st.u = _transport(st.u, t_new)
    st.t, st.p, st.s, st.radius = t_new, end.copy(), st.s + L, r1


def _add_arc(prims, st: _State, m, R, phi, r1, label, ci, pi):
    center = st.p + R * m
    u = -m
    v = st.t.copy()
    prims.append(Primitive("arc", st.radius, r1, st.s, st.s + R * phi, label, ci, pi,
                           center=center, u=u, v=v, R=R, phi=phi))
    axis = np.cross(st.t, m)
    axis /= np.linalg.norm(axis)
    st.p = center + R * (math.cos(phi) * u + math.sin(phi) * v)
    st.t = _normalise(_rotate(st.t, axis, phi))
    st.u = _transport(_rotate(st.u, axis, phi), st.t)
    st.s += R * phi
    st.radius = r1


def _build_piece(ctx, raw, path, st: _State, prims, robot, ci, pi):
    if not isinstance(raw, dict):
        ctx.fail(path, _show(raw), "a table with a 'kind'")
    kind = raw.get("kind", None)
    if kind is None:
        raise ProblemFileError(
            f"{ctx.name}: missing field '{path}.kind' (expected one of "
            f"{', '.join(_PIECE_KEYS)}).", file=ctx.file, field=f"{path}.kind")
    if not isinstance(kind, str) or kind not in _PIECE_KEYS:
        close = difflib.get_close_matches(str(kind), list(_PIECE_KEYS), n=1)
        ctx.fail(f"{path}.kind", _show(kind), "one of " + ", ".join(f'"{k}"' for k in _PIECE_KEYS),
                 f"Did you mean \"{close[0]}\"?" if close else "")
    tb = _Table(ctx, raw, path, _PIECE_KEYS[kind])
    s0 = st.s
    if kind == "straight":
        r0, r1 = _piece_radii(ctx, tb, st, robot)
        L = units.mm_to_m(tb.num("length_mm", positive=True, unit="mm"))
        st.radius = r0
        _add_segment(prims, st, st.p + L * st.t, r1, path, ci, pi)
        params = {"length": L}
    elif kind == "arc":
        r0, r1 = _piece_radii(ctx, tb, st, robot)
        R = units.mm_to_m(tb.num("radius_mm", positive=True, unit="mm"))
        ang = tb.num("angle_deg", unit="deg")
        if not 0 < ang < 360:
            ctx.fail(tb.p("angle_deg"), f"{ang!r}", "a number of degrees in (0, 360)",
                     "Give the turn's side with 'turn' / 'direction_deg', not a sign.")
        m = _turn_vector(ctx, tb, st)
        st.radius = r0
        _check_fold(ctx, tb.p("radius_mm"), R, R, max(r0, r1))
        _add_arc(prims, st, m, R, units.deg_to_rad(ang), r1, path, ci, pi)
        params = {"radius": R, "angle": units.deg_to_rad(ang)}
    elif kind == "helix":
        if ctx.dim == 2:
            ctx.fail(f"{path}.kind", '"helix"', "straight, arc or polyline in a 2D problem")
        r0, r1 = _piece_radii(ctx, tb, st, robot)
        R = units.mm_to_m(tb.num("radius_mm", positive=True, unit="mm"))
        pitch = units.mm_to_m(tb.num("pitch_mm", nonneg=True, unit="mm per turn"))
        ang = units.deg_to_rad(tb.num("angle_deg", positive=True, hi=7200.0,
                                      unit="deg, at most 20 turns"))
        hand = tb.str_("handedness", "right", choices=("right", "left"))
        c = pitch / (2 * math.pi)
        _check_fold(ctx, tb.p("radius_mm"), R, (R * R + c * c) / R, max(r0, r1))
        m = _turn_vector(ctx, tb, st)
        st.radius = r0
        _build_helix(st, prims, m, R, pitch, ang, hand, r1, path, ci, pi)
        params = {"radius": R, "pitch": pitch, "angle": ang, "handedness": hand}
    else:  # polyline
        params = _build_polyline(ctx, tb, st, prims, robot, path, ci, pi)
    return Piece(kind, s0, st.s, params)


def _build_helix(st, prims, m, R, pitch, total, hand, r1, label, ci, pi):
    """A helix starting at st.p along st.t, its axis on the side m; sampled into segments."""
    lam = math.atan2(pitch, 2 * math.pi * R)             # pitch angle
    b = np.cross(m, st.t) if hand == "right" else np.cross(st.t, m)
    axis = math.sin(lam) * st.t + math.cos(lam) * b
    e_phi = math.cos(lam) * st.t - math.sin(lam) * b
    c = st.p + R * m
    n_samples = max(8, int(math.ceil(total / math.radians(2.0))))
    ang = np.linspace(0.0, total, n_samples + 1)
    pts = (c[None, :] - R * np.cos(ang)[:, None] * m[None, :]
           + R * np.sin(ang)[:, None] * e_phi[None, :]
           + (pitch / (2 * math.pi)) * ang[:, None] * axis[None, :])
    rads = st.radius + (r1 - st.radius) * ang / total
    for k in range(1, len(pts)):
        _add_segment(prims, st, pts[k], rads[k], label, ci, pi)
    tan = R * math.sin(total) * m + R * math.cos(total) * e_phi + pitch / (2 * math.pi) * axis
    st.t = _normalise(tan)
    st.u = _transport(st.u, st.t)


def _build_polyline(ctx, tb: _Table, st: _State, prims, robot, path, ci, pi):
    raw = tb.raw("points_mm", expected="an array of points in mm")
    if not isinstance(raw, list) or len(raw) < 1:
        ctx.fail(tb.p("points_mm"), _show(raw), "an array of at least one point (mm)")
    pts = [_vec(ctx, _join(tb.p("points_mm"), k), v) for k, v in enumerate(raw)]
    if tb.has("inner_diameters_mm") and tb.has("inner_diameter_mm"):
        ctx.fail_msg(tb.p("inner_diameters_mm"),
                     "give either inner_diameter_mm or inner_diameters_mm, not both.")
    if tb.has("inner_diameter_mm"):
        r_start, _ = _piece_radii(ctx, tb, st, robot)
        radii = [r_start] * len(pts)
        st.radius = r_start
    elif tb.has("inner_diameters_mm"):
        dr = tb.raw("inner_diameters_mm")
        if not isinstance(dr, list) or len(dr) != len(pts):
            ctx.fail(tb.p("inner_diameters_mm"), _show(dr),
                     f"an array of {len(pts)} diameters in mm (one per point)")
        radii = []
        for k, d in enumerate(dr):
            p = _join(tb.p("inner_diameters_mm"), k)
            if not _is_number(d) or not 0 < d <= MAX_MM:
                ctx.fail(p, _show(d), f"a positive number up to {MAX_MM:g} (mm)")
            _check_diameter(ctx, p, units.mm_to_m(float(d)), robot)
            radii.append(0.5 * units.mm_to_m(float(d)))
    else:
        radii = [st.radius] * len(pts)
    corner = units.mm_to_m(tb.num("corner_radius_mm", 0.0, nonneg=True, unit="mm"))
    verts = [st.p.copy()] + pts
    vrad = [st.radius] + radii
    if corner > 0:
        _check_fold(ctx, tb.p("corner_radius_mm"), corner, corner, max(vrad))
    # drop a first point that repeats the current end
    first = 1                                   # index in verts of points_mm[0]
    if np.linalg.norm(verts[1] - verts[0]) < 1e-9:
        verts.pop(0)
        vrad.pop(0)
        first = 0
    if len(verts) < 2:
        ctx.fail(tb.p("points_mm"), "a single point at the current end",
                 "at least one point away from the end of the previous piece")
    for k in range(1, len(verts)):
        if np.linalg.norm(verts[k] - verts[k - 1]) < 1e-9:
            ctx.fail(_join(tb.p("points_mm"), k - first), "a repeat of the previous point",
                     "distinct consecutive points")
    if corner > 0 and len(verts) >= 2:
        d0 = _normalise(verts[1] - verts[0])
        if np.degrees(math.acos(np.clip(d0 @ st.t, -1, 1))) > 0.5:
            ctx.fail_msg(tb.p("points_mm"),
                         "with corner_radius_mm the first leg must leave along the current "
                         f"centreline direction {np.round(st.t, 4).tolist()} (it leaves along "
                         f"{np.round(d0, 4).tolist()}): put the first point on that line.")
    # legs with fillets
    tlen = [0.0] * len(verts)                  # tangent length eaten at each vertex
    turn = [0.0] * len(verts)
    for k in range(1, len(verts) - 1):
        d1 = _normalise(verts[k] - verts[k - 1])
        d2 = _normalise(verts[k + 1] - verts[k])
        ang = math.acos(float(np.clip(d1 @ d2, -1.0, 1.0)))
        turn[k] = ang
        if corner > 0 and ang > 1e-9:
            if ang > math.radians(179):
                ctx.fail_msg(_join(tb.p("points_mm"), k - first),
                             "the polyline turns back on itself (a corner of 179 deg or more).")
            tlen[k] = corner * math.tan(0.5 * ang)
    for k in range(len(verts) - 1):
        leg = float(np.linalg.norm(verts[k + 1] - verts[k]))
        if tlen[k] + tlen[k + 1] > leg + 1e-9:
            ctx.fail(tb.p("corner_radius_mm"), f"{units.m_to_mm(corner):g} mm",
                     f"a radius whose fillets fit the legs (leg {k} is "
                     f"{units.m_to_mm(leg):.1f} mm long but its fillets need "
                     f"{units.m_to_mm(tlen[k] + tlen[k + 1]):.1f} mm)")
    for k in range(1, len(verts)):
        d = _normalise(verts[k] - verts[k - 1])
        leg = float(np.linalg.norm(verts[k] - verts[k - 1]))
        if k == 1:
            st.t = d
            st.u = _transport(st.u, d)
        # straight part of the leg, up to the start of the fillet at vertex k
        end = verts[k] - tlen[k] * d if k < len(verts) - 1 else verts[k]
        frac = (leg - tlen[k]) / leg if k < len(verts) - 1 else 1.0
        r_end = vrad[k - 1] + frac * (vrad[k] - vrad[k - 1])
        _add_segment(prims, st, end, r_end, path, ci, pi)
        if k < len(verts) - 1:
            d2 = _normalise(verts[k + 1] - verts[k])
            if tlen[k] > 0:
                m = d2 - (d2 @ d) * d
                m /= np.linalg.norm(m)
                _add_arc(prims, st, m, corner, turn[k], vrad[k], path, ci, pi)
            else:
                st.t = d2
                st.u = _transport(st.u, d2)
    return {"points": np.array(verts), "corner_radius": corner}


def _build_channel(ctx, raw, ci, st: _State, robot) -> tuple[Channel, _State]:
    path = f"channel[{ci}]"
    tb = _Table(ctx, raw, path, _CHANNEL_KEYS)
    name = tb.str_("name", f"channel{ci}")
    d = units.mm_to_m(tb.num("inner_diameter_mm", positive=True, unit="mm"))
    _check_diameter(ctx, tb.p("inner_diameter_mm"), d, robot)
    prims: list[Primitive] = []
    if tb.has("start_mm"):
        start = tb.vec("start_mm")
        if np.linalg.norm(start - st.p) > 1e-9:       # straight connector, not a tube
            gap = float(np.linalg.norm(start - st.p))
            st.s += gap
        st.p = start
    if tb.has("direction"):
        st.t = tb.vec("direction", unit=True)
        st.u = _transport(st.u, st.t)
    if tb.has("reference"):
        u = tb.vec("reference", unit=True)
        if abs(u @ st.t) > math.sin(math.radians(1)):
            ctx.fail(tb.p("reference"), _show(tb.raw("reference")),
                     "a direction perpendicular to the channel's start direction")
        st.u = _transport(u, st.t)
    st.radius = 0.5 * d
    pieces_raw = tb.raw("pieces", expected="an array of piece tables ([[channel.pieces]])")
    if not isinstance(pieces_raw, list) or not pieces_raw:
        ctx.fail(tb.p("pieces"), _show(pieces_raw), "a non-empty array of piece tables")
    pieces = []
    for pi, praw in enumerate(pieces_raw):
        pieces.append(_build_piece(ctx, praw, f"{path}.pieces[{pi}]", st, prims, robot, ci, pi))
    if not prims:
        ctx.fail_msg(tb.p("pieces"), "the channel has zero length.")
    s, pts, tan, rad = _sample_primitives(prims, SAMPLE_DS)
    return Channel(name, s, pts, tan, rad, tuple(pieces), tuple(prims)), st


def _sample_primitives(prims, ds):
    ss, pp, tt, rr = [], [], [], []
    for k, pr in enumerate(prims):
        n = max(1, int(math.ceil(pr.length / ds)))
        t = np.linspace(0.0, 1.0, n + 1)
        if k > 0:
            t = t[1:]
        p, tan, rad = pr.at(t)
        ss.append(pr.s0 + t * pr.length)
        pp.append(p)
        tt.append(tan)
        rr.append(rad)
    return (np.concatenate(ss), np.concatenate(pp), np.concatenate(tt), np.concatenate(rr))


# ============================================================================ solids
_SOLID_KEYS = {
    "sphere": ("name", "shape", "center_mm", "radius_mm"),
    "box": ("name", "shape", "center_mm", "size_mm", "axis", "reference"),
    "cylinder": ("name", "shape", "center_mm", "radius_mm", "length_mm", "axis"),
    "capsule": ("name", "shape", "a_mm", "b_mm", "radius_mm"),
    "prism": ("name", "shape", "polygon_mm", "z_range_mm", "origin_mm", "axis", "reference"),
    "mesh": ("name", "shape", "file", "position_mm", "scale"),
}


def _frame_from(ctx, tb: _Table, axis_key="axis", ref_key="reference"):
    """Local frame (3, 3) (columns x, y, z) from optional 'axis' (z) and 'reference' (x)."""
    z = tb.vec(axis_key, None, unit=True) if axis_key in tb.known else None
    if z is None:
        z = np.array([0.0, 0.0, 1.0])
    x = tb.vec(ref_key, None, unit=True) if ref_key in tb.known else None
    if x is None:
        x = _transport(np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9
                       else np.array([0.0, 1.0, 0.0]), z)
    else:
        if abs(x @ z) > math.sin(math.radians(1)):
            ctx.fail(tb.p(ref_key), _show(tb.raw(ref_key)),
                     f"a direction perpendicular to '{tb.p(axis_key)}'")
        x = _transport(x, z)
    return np.column_stack([x, np.cross(z, x), z])


def _build_solid(ctx, raw, path, cls, allowed):
    if not isinstance(raw, dict):
        ctx.fail(path, _show(raw), "a table with a 'shape'")
    shape = raw.get("shape")
    if shape is None:
        raise ProblemFileError(f"{ctx.name}: missing field '{path}.shape' (expected one of "
                               f"{', '.join(allowed)}).", file=ctx.file, field=f"{path}.shape")
    if not isinstance(shape, str) or shape not in allowed:
        ctx.fail(f"{path}.shape", _show(shape), "one of " + ", ".join(f'"{a}"' for a in allowed))
    tb = _Table(ctx, raw, path, _SOLID_KEYS[shape])
    name = tb.str_("name", f"{path}")
    if shape == "sphere":
        return cls("sphere", name, center=tb.vec("center_mm"),
                   radius=units.mm_to_m(tb.num("radius_mm", positive=True, unit="mm")))
    if shape == "box":
        size = tb.raw("size_mm", expected="an array of sizes in mm")
        okn = (2, 3) if ctx.dim == 2 else (3,)
        if (not isinstance(size, list) or len(size) not in okn or not all(
                _is_number(x) and 0 < x <= MAX_MM for x in size)):
            ctx.fail(tb.p("size_mm"), _show(size),
                     f"an array of {' or '.join(map(str, okn))} positive sizes in mm "
                     "(full edge lengths along the box's local x, y, z)")
        half = np.full(3, 1.0)                     # 2D boxes: 1 m deep (z plays no role)
        half[:len(size)] = 0.5 * units.mm_to_m(np.array(size, dtype=float))
        return cls("box", name, center=tb.vec("center_mm"), rotation=_frame_from(ctx, tb),
                   half_extents=half)
    if shape == "cylinder":
        return cls("cylinder", name, center=tb.vec("center_mm"),
                   rotation=_frame_from(ctx, tb),
                   radius=units.mm_to_m(tb.num("radius_mm", positive=True, unit="mm")),
                   half_length=0.5 * units.mm_to_m(tb.num("length_mm", positive=True, unit="mm")))
    if shape == "capsule":
        return cls("capsule", name, a=tb.vec("a_mm"), b=tb.vec("b_mm"),
                   radius=units.mm_to_m(tb.num("radius_mm", positive=True, unit="mm")))
    if shape == "prism":
        return _build_prism(ctx, tb, cls, name)
    # mesh
    fname = tb.str_("file")
    scale = tb.num("scale", 1.0, positive=True, unit="mesh units to mm")
    offset = tb.vec("position_mm", None)
    p = Path(fname)
    if ctx.base_dir is not None:
        # a problem file must be self-contained: its meshes live beside it (the problem's
        # sha256 covers the file only, so a mesh elsewhere could change unnoticed)
        if p.is_absolute() or os.path.normpath(fname).split(os.sep)[0] == os.pardir:
            ctx.fail(tb.p("file"), f"'{fname}'", "a path relative to the problem file that "
                     "stays inside its directory (e.g. \"meshes/part.stl\")",
                     "Copy the mesh next to the problem file (or below it) and give that "
                     "relative path, so the problem is self-contained.")
        p = ctx.base_dir / p
    tris = _read_mesh(ctx, tb.p("file"), p) * scale
    extent = float(np.abs(tris).max()) if np.all(np.isfinite(tris)) else math.inf
    if extent > MAX_MM:
        ctx.fail(tb.p("scale"), f"{scale!r}", f"a scale that keeps the mesh within "
                 f"+-{MAX_MM:g} mm (scaled, it reaches {extent:.3g} mm)",
                 "The mesh file's units times scale must be mm: check the scale.")
    tris = units.mm_to_m(tris)
    if offset is not None:
        tris = tris + offset[None, None, :]
    from .geometry import MeshSDF  # local import: geometry imports this module
    try:
        MeshSDF(tris, str(p))
    except ValueError as exc:
        ctx.fail(tb.p("file"), f"'{p}'", "a closed, non-degenerate triangle mesh",
                 f"({exc}).")
    return cls("mesh", name, triangles=tris, source=str(p),
               center=tris.reshape(-1, 3).mean(axis=0))


def _build_prism(ctx, tb: _Table, cls, name):
    raw = tb.raw("polygon_mm", expected="an array of [x, y] points in mm")
    ok = isinstance(raw, list) and len(raw) >= 3 and all(
        isinstance(q, list) and len(q) == 2 and all(
            _is_number(x) and abs(x) <= MAX_MM for x in q) for q in raw)
    if not ok:
        ctx.fail(tb.p("polygon_mm"), _show(raw), "an array of at least 3 [x, y] points in mm "
                 "(the outline in the prism's local x-y plane)")
    poly = units.mm_to_m(np.array(raw, dtype=float))
    area = 0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1)
                              - np.roll(poly[:, 0], -1) * poly[:, 1]))
    if abs(area) < 1e-12:
        ctx.fail(tb.p("polygon_mm"), "a polygon of zero area", "a simple polygon")
    if tb.has("z_range_mm"):
        zr = tb.raw("z_range_mm")
        if (not isinstance(zr, list) or len(zr) != 2 or not all(
                _is_number(x) and abs(x) <= MAX_MM for x in zr) or not zr[1] > zr[0]):
            ctx.fail(tb.p("z_range_mm"), _show(zr), "[z_min, z_max] in mm with z_max > z_min")
        z0, z1 = (units.mm_to_m(float(x)) for x in zr)
    elif ctx.dim == 2:
        z0, z1 = -1.0, 1.0
    else:
        raise ProblemFileError(f"{ctx.name}: missing field '{tb.p('z_range_mm')}' (expected "
                               "[z_min, z_max] in mm along the prism axis).",
                               file=ctx.file, field=tb.p("z_range_mm"))
    origin = tb.vec("origin_mm", None)
    origin = np.zeros(3) if origin is None else origin
    rot = _frame_from(ctx, tb)
    return cls("prism", name, center=origin + rot[:, 2] * 0.5 * (z0 + z1), rotation=rot,
               polygon=poly, half_length=0.5 * (z1 - z0))


def _mesh_coords(parts) -> list[float]:
    """Three finite coordinates from an STL 'vertex x y z' or OBJ 'v x y z' line."""
    xyz = [float(x) for x in parts[1:4]]
    if len(xyz) != 3 or not all(math.isfinite(x) for x in xyz):
        raise ValueError(f"bad vertex line {' '.join(parts)!r}")
    return xyz


def _read_mesh(ctx, path, p: Path) -> np.ndarray:
    """Read an ASCII STL or OBJ file into (T, 3, 3) triangles (file units)."""
    expected = "a path to an ASCII STL or OBJ mesh, relative to the problem file"
    try:
        is_file = p.is_file()
        exists = is_file or p.exists()
    except OSError as exc:                      # e.g. a symlink loop (ELOOP)
        ctx.fail(path, f"'{p}' ({exc.strerror or exc})", expected)
    if not exists:
        what = "a broken or looping symlink" if p.is_symlink() else "no such file"
        ctx.fail(path, f"'{p}' ({what})", expected)
    if not is_file:
        ctx.fail(path, f"'{p}' (a directory or special file, not a regular file)", expected)
    if p.stat().st_size > MAX_MESH_BYTES:
        ctx.fail(path, f"'{p}' ({p.stat().st_size / 1e6:.3g} MB)",
                 f"a mesh file of at most {MAX_MESH_BYTES / 1e6:.3g} MB",
                 "Signed distances to meshes are brute force over triangles: decimate the "
                 "mesh or model the part with box/cylinder/prism solids.")
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError):
        ctx.fail(path, f"'{p}' (not a readable text file)", "an ASCII STL or OBJ mesh "
                 "(binary STL is not supported: convert it to ASCII)")
    tris = []
    try:
        if p.suffix.lower() == ".obj":
            verts = []
            for line in text.splitlines():
                parts = line.split()
                if not parts:
                    continue
                if parts[0] == "v":
                    verts.append(_mesh_coords(parts))
                elif parts[0] == "f":
                    idx = [int(x.split("/")[0]) for x in parts[1:]]
                    idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                    if any(not 0 <= i < len(verts) for i in idx):
                        raise IndexError("face index out of range")
                    for k in range(1, len(idx) - 1):     # fan triangulation
                        tris.append([verts[idx[0]], verts[idx[k]], verts[idx[k + 1]]])
        else:
            cur = []
            for line in text.splitlines():
                parts = line.split()
                if parts and parts[0] == "vertex":
                    cur.append(_mesh_coords(parts))
                    if len(cur) == 3:
                        tris.append(cur)
                        cur = []
    except (ValueError, IndexError) as exc:
        ctx.fail(path, f"'{p}' (unparseable: {str(exc)[:80]})", "a valid ASCII STL or OBJ mesh")
    if len(tris) < 4:
        ctx.fail(path, f"'{p}' with {len(tris)} triangles", "a closed triangle mesh (>= 4 "
                 "triangles) in ASCII STL or OBJ")
    return np.array(tris, dtype=float)


# ============================================================================ top level
_TOP_KEYS = ("format", "name", "description", "dim", "bend_mode", "margin_mm", "gravity",
             "robot", "entry", "channel", "chamber", "obstacle", "checkpoint", "goal", "paper",
             "reference")
_PAPER_KEYS = ("scenario", "figure", "notes")
_ENTRY_KEYS = ("position_mm", "direction", "reference")
_GOAL_KEYS = ("position_mm", "at_end", "tolerance_mm", "approach")
_CHECKPOINT_KEYS = ("name", "s_mm", "position_mm", "axis", "inner_diameter_mm", "thickness_mm")
_REFERENCE_KEYS = ("signed_bends_deg", "bends_deg", "directions_deg")


def schema() -> dict:
    """The JSON Schema (draft 2020-12) of problem files, shipped as package data.

    It checks structure, types and simple ranges; :func:`load_problem` checks more
    (geometry, the robot's fit, free space).
    """
    from importlib import resources

    return json.loads(resources.files("planner").joinpath(SCHEMA_RESOURCE).read_text())


def load_problem(path) -> Problem:
    """Load and validate a problem file (TOML).  Raises ProblemFileError (exit code 2)."""
    p = Path(path)
    name = str(path)
    try:
        info = p.stat()
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError
        if not stat.S_ISREG(info.st_mode):
            raise ProblemFileError(f"{name}: not a regular file (a device, pipe or socket), "
                                   "expected a problem file (.toml).", file=name)
        if info.st_size > MAX_FILE_BYTES:
            raise ProblemFileError(f"{name}: is {info.st_size / 1e6:.3g} MB, expected a problem "
                                   f"file of at most {MAX_FILE_BYTES / 1e6:.3g} MB (a TOML file "
                                   "written by hand; put large geometry in mesh files).",
                                   file=name)
        data_bytes = p.read_bytes()
    except FileNotFoundError:
        raise ProblemFileError(f"{name}: no such problem file. Check the path (problem files "
                               "live in problems/, e.g. problems/c_gentle.toml).",
                               file=name) from None
    except IsADirectoryError:
        raise ProblemFileError(f"{name}: is a directory, expected a problem file (.toml).",
                               file=name) from None
    except OSError as exc:
        raise ProblemFileError(f"{name}: cannot read the problem file ({exc.strerror or exc}). "
                               "Check the path and its permissions.", file=name) from None
    try:
        data = tomllib.loads(data_bytes.decode("utf-8"))
    except UnicodeDecodeError:
        raise ProblemFileError(f"{name}: not a text (UTF-8) file; a problem file is TOML.",
                               file=name) from None
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(f"{name}: not valid TOML: {exc}. Fix the syntax there (see "
                               "docs/problem-format.md).", file=name) from None
    return problem_from_dict(data, file=name, sha256=hashlib.sha256(data_bytes).hexdigest(),
                             base_dir=p.parent)


def problem_from_dict(data: dict, *, file: str | None = None, sha256: str = "",
                      base_dir=None) -> Problem:
    """Validate an already-parsed problem table (as from ``tomllib``) into a Problem.

    ``file`` names the source in messages; ``base_dir`` resolves relative mesh
    paths; ``sha256`` defaults to the digest of the canonical JSON of ``data``.
    Raises ProblemFileError naming the field path, the found and the expected value.
    """
    ctx = _Ctx(file, Path(base_dir) if base_dir is not None else None)
    top = _Table(ctx, data, "", _TOP_KEYS)
    fmt = top.raw("format", expected=f'"{FORMAT}"')
    if fmt != FORMAT:
        ctx.fail("format", _show(fmt), f'"{FORMAT}"', "This loader reads format version 1 only.")
    ctx.dim = top.int_("dim", choices=(2, 3))
    name = top.str_("name")
    description = top.str_("description", "")
    bend_mode = top.str_("bend_mode", choices=("gentle", "sharp"))
    margin = units.mm_to_m(top.num("margin_mm", 0.0, nonneg=True, unit="mm"))
    gravity = None
    if top.has("gravity"):
        g = top.raw("gravity")
        if (ctx.dim == 2 and isinstance(g, list) and len(g) == 3
                and isinstance(g[2], (int, float)) and g[2] != 0):
            ctx.fail("gravity", _show(g), "a vector in the x-y plane (m/s^2) in a 2D problem",
                     "A planar model cannot carry out-of-plane gravity: leave gravity out for "
                     "a horizontal rig, or make the problem 3D.")
        gravity = _vec(ctx, "gravity", g, mm=False)
    robot_raw = top.raw("robot", {}, "a table")
    if not isinstance(robot_raw, dict):
        ctx.fail("robot", _show(robot_raw), "a table of robot parameters")
    robot = RobotSpec.from_mm_dict(robot_raw, file=ctx.name, prefix="robot")
    if robot.segment_count > MAX_SEGMENTS:
        ctx.fail("robot.segment_count", str(robot.segment_count),
                 f"at most {MAX_SEGMENTS} segments")
    if units.m_to_mm(max(robot.segment_length, robot.diameter)) > MAX_MM:
        ctx.fail("robot.segment_length_mm", f"{units.m_to_mm(robot.segment_length):g}",
                 f"a robot no larger than {MAX_MM:g} mm per segment")

    # entry
    et = top.table("entry", _ENTRY_KEYS)
    e_pos = et.vec("position_mm")
    e_dir = et.vec("direction", unit=True)
    if ctx.dim == 2:
        e_ref = np.cross([0.0, 0.0, 1.0], e_dir)
        if et.has("reference"):
            given = et.vec("reference", unit=True)
            if np.linalg.norm(given - e_ref) > 1e-6:
                ctx.fail(et.p("reference"), _show(et.raw("reference")),
                         f"the left normal z x d = {np.round(e_ref, 6).tolist()} in 2D "
                         "(or leave it out)")
    elif et.has("reference"):
        e_ref = et.vec("reference", unit=True)
        if abs(e_ref @ e_dir) > math.sin(math.radians(1)):
            ctx.fail(et.p("reference"), _show(et.raw("reference")),
                     "a direction perpendicular to entry.direction")
        e_ref = _transport(e_ref, e_dir)
    else:
        e_ref = _perp_reference(e_dir)
    entry = Entry(e_pos, e_dir, e_ref)

    # channels
    st = _State(e_pos.copy(), e_dir.copy(), e_ref.copy(), 0.0, 0.0)
    channels = []
    for ci, raw in enumerate(top.array_of_tables("channel", min_len=1)):
        ch, st = _build_channel(ctx, raw, ci, st, robot)
        channels.append(ch)

    chambers = tuple(_build_solid(ctx, raw, f"chamber[{k}]", Chamber, ("sphere", "box",
                                                                       "cylinder"))
                     for k, raw in enumerate(top.array_of_tables("chamber", [])))
    obstacles = tuple(_build_solid(ctx, raw, f"obstacle[{k}]", Obstacle, tuple(_SOLID_KEYS))
                      for k, raw in enumerate(top.array_of_tables("obstacle", [])))

    # goal
    gt = top.table("goal", _GOAL_KEYS)
    at_end = gt.bool_("at_end", False)
    if at_end and gt.has("position_mm"):
        ctx.fail_msg("goal", "give either position_mm or at_end = true, not both.")
    if not at_end and not gt.has("position_mm"):
        raise ProblemFileError(f"{ctx.name}: missing field 'goal.position_mm' (expected a "
                               "position in mm, or at_end = true for the end of the last "
                               "channel).", file=ctx.file, field="goal.position_mm")
    tol = units.mm_to_m(gt.num("tolerance_mm", positive=True, unit="mm"))
    approach = gt.vec("approach", None, unit=True)
    g_pos = st.p.copy() if at_end else gt.vec("position_mm")

    # route: channels (+ connectors) + final straight to the goal
    route = _build_route(channels, entry, g_pos)
    goal = Goal(g_pos, tol, approach)

    # checkpoints
    checkpoints = []
    names = set()
    route_len = float(route[0][-1])
    for k, raw in enumerate(top.array_of_tables("checkpoint", [])):
        path = f"checkpoint[{k}]"
        ct = _Table(ctx, raw, path, _CHECKPOINT_KEYS)
        cname = ct.str_("name")
        if cname in names:
            ctx.fail(ct.p("name"), f'"{cname}"', "a name not used by another checkpoint")
        names.add(cname)
        d = units.mm_to_m(ct.num("inner_diameter_mm", positive=True, unit="mm"))
        _check_diameter(ctx, ct.p("inner_diameter_mm"), d, robot)
        thick = units.mm_to_m(ct.num("thickness_mm", 3.0, positive=True, unit="mm"))
        if ct.has("s_mm") == ct.has("position_mm"):
            ctx.fail_msg(path, "give exactly one of s_mm (arc length along the route) and "
                         "position_mm.")
        if ct.has("s_mm"):
            s_c = units.mm_to_m(ct.num("s_mm", nonneg=True, unit="mm"))
            if s_c > route_len + 1e-9:
                ctx.fail(ct.p("s_mm"), f"{units.m_to_mm(s_c):g}",
                         f"at most the route length {units.m_to_mm(route_len):.3f} mm")
            pos, ax = (a[0] for a in _route_at(route, s_c))
            if ct.has("axis"):
                ax = ct.vec("axis", unit=True)
        else:
            pos = ct.vec("position_mm")
            ax = ct.vec("axis", None, unit=True)
            s_c = _project_on_route(route, pos)
            if ax is None:
                ax = _route_at(route, s_c)[1][0]
        checkpoints.append(Checkpoint(cname, pos, ax, 0.5 * d, float(s_c), thick))

    # paper / reference
    paper = None
    if top.has("paper"):
        pt = top.table("paper", _PAPER_KEYS)
        paper = {"scenario": pt.str_("scenario")}
        for key in ("figure", "notes"):
            if pt.has(key):
                paper[key] = pt.str_(key)
    reference = None
    if top.has("reference"):
        reference = _parse_reference(ctx, top.table("reference", _REFERENCE_KEYS), robot)

    problem = Problem(
        name=name, file=file, sha256=sha256 or _dict_digest(data), dim=ctx.dim, robot=robot,
        bend_mode=bend_mode, margin=margin, gravity=gravity, entry=entry,
        channels=tuple(channels), chambers=chambers, obstacles=obstacles,
        checkpoints=tuple(checkpoints), goal=goal, paper=paper, description=description,
        reference=reference, route=route)
    _check_free(ctx, problem)
    return problem


def _dict_digest(data) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _parse_reference(ctx, tb: _Table, robot: RobotSpec):
    n = robot.segment_count

    def nums(key):
        v = tb.raw(key, expected=f"an array of {n} numbers (deg)")
        if (not isinstance(v, list) or len(v) != n or not all(
                _is_number(x) and abs(x) <= 360.0 for x in v)):
            ctx.fail(tb.p(key), _show(v), f"an array of {n} numbers in degrees (finite, "
                     "within +-360; one per segment slot, robot.segment_count)")
        return units.deg_to_rad(np.array(v, dtype=float))

    limit = units.rad_to_deg(robot.bend_limit_max)
    if ctx.dim == 2:
        if tb.has("bends_deg") or tb.has("directions_deg"):
            ctx.fail_msg(tb.path, "a 2D problem gives signed_bends_deg (> 0 = left).")
        b = nums("signed_bends_deg")
        if np.max(np.abs(b)) > robot.bend_limit_max + 1e-12:
            ctx.fail(tb.p("signed_bends_deg"), f"up to {np.max(np.abs(units.rad_to_deg(b))):g}",
                     f"bends within +-{limit:g} deg (robot.bend_limit_max_deg)")
        return b
    if tb.has("signed_bends_deg"):
        ctx.fail_msg(tb.path, "a 3D problem gives bends_deg and directions_deg.")
    th = nums("bends_deg")
    gm = nums("directions_deg")
    if np.any(th < 0) or np.max(th) > robot.bend_limit_max + 1e-12:
        ctx.fail(tb.p("bends_deg"), _show(tb.raw("bends_deg")),
                 f"bend magnitudes in [0, {limit:g}] deg")
    return np.stack([th * np.cos(gm), th * np.sin(gm)], axis=-1)


def _build_route(channels, entry: Entry, goal_pos):
    """Concatenate channel samples (with straight connectors) and a final leg to the goal."""
    ss, pp, tt = [np.zeros(1)], [entry.position[None, :]], [entry.direction[None, :]]
    s_cur, p_cur = 0.0, entry.position
    for ch in channels:
        gap = float(np.linalg.norm(ch.points[0] - p_cur))
        if gap > 1e-9:
            ss.append(np.array([s_cur + gap]))
            pp.append(ch.points[:1])
            tt.append(((ch.points[0] - p_cur) / gap)[None, :])
        ss.append(ch.s[1:] if gap <= 1e-9 else ch.s[1:])
        pp.append(ch.points[1:])
        tt.append(ch.tangents[1:])
        s_cur, p_cur = float(ch.s[-1]), ch.points[-1]
    gap = float(np.linalg.norm(goal_pos - p_cur))
    if gap > 1e-9:
        n = max(1, int(math.ceil(gap / SAMPLE_DS)))
        t = np.linspace(0.0, 1.0, n + 1)[1:]
        d = (goal_pos - p_cur) / gap
        ss.append(s_cur + t * gap)
        pp.append(p_cur[None, :] + t[:, None] * (goal_pos - p_cur)[None, :])
        tt.append(np.broadcast_to(d, (n, 3)))
    s = np.concatenate(ss)
    pts = np.concatenate(pp)
    tan = _normalise(np.concatenate(tt))
    return s, pts, tan


def _route_at(route, s_query):
    s, pts, tan = route
    q = np.clip(np.atleast_1d(np.asarray(s_query, dtype=float)), 0.0, s[-1])
    return _interp_rows(q, s, pts), _normalise(_interp_rows(q, s, tan))


def _project_on_route(route, point) -> float:
    s, pts, _ = route
    a, b = pts[:-1], pts[1:]
    d = b - a
    L2 = np.maximum((d * d).sum(-1), _EPS)
    t = np.clip(((point[None, :] - a) * d).sum(-1) / L2, 0.0, 1.0)
    q = a + t[:, None] * d
    k = int(np.argmin(((q - point[None, :]) ** 2).sum(-1)))
    return float(s[k] + t[k] * (s[k + 1] - s[k]))


def _check_free(ctx, problem: Problem):
    """The entry and the goal must lie in free space (raises ProblemFileError)."""
    from . import geometry  # local import: geometry imports this module

    pts = np.stack([problem.entry.position, problem.goal.position])
    sd = geometry.signed_distance(problem, pts)
    if sd[0] < 0:
        ctx.fail("entry.position_mm", str(np.round(units.m_to_mm(pts[0]), 3).tolist()),
                 "a point inside the free space (a channel or chamber)",
                 f"It is {units.m_to_mm(-sd[0]):.2f} mm inside material.")
    if sd[1] < 0:
        ctx.fail("goal.position_mm", str(np.round(units.m_to_mm(pts[1]), 3).tolist()),
                 "a point inside the free space (a channel or chamber)",
                 f"It is {units.m_to_mm(-sd[1]):.2f} mm inside material: move it off the "
                 "wall by at least the body radius plus the margin.")


def _discretise_route(problem: Problem) -> np.ndarray:
    """Route -> per-slot bends (see Problem.reference_bends)."""
    L = problem.robot.segment_length
    n = problem.robot.segment_count
    s, pts, _ = problem.centreline(ds=min(SAMPLE_DS, L / 60))
    joints = [pts[0]]
    k = 0
    for _ in range(n):
        p = joints[-1]
        d = np.linalg.norm(pts[k:] - p[None, :], axis=1)
        idx = np.nonzero(d >= L)[0]
        if len(idx) == 0:          # route exhausted: continue straight along the last chord
            last = joints[-1] - joints[-2] if len(joints) > 1 else problem.entry.direction * L
            joints.append(joints[-1] + last / np.linalg.norm(last) * L)
            continue
        j = k + int(idx[0])
        # interpolate the crossing of |x - p| = L between samples j-1 and j
        a, b = pts[j - 1], pts[j]
        da, db = d[idx[0] - 1] if idx[0] > 0 else 0.0, d[idx[0]]
        t = (L - da) / max(db - da, _EPS)
        joints.append(a + t * (b - a))
        k = j
    J = np.array(joints)
    chords = _normalise(np.diff(J, axis=0))
    e3 = problem.entry.direction
    e1 = problem.entry.reference
    out = np.zeros((n, 2))
    for i in range(n):
        c = chords[i]
        e2 = np.cross(e3, e1)
        ang = math.atan2(np.linalg.norm(np.cross(e3, c)), float(e3 @ c))
        gamma = math.atan2(float(c @ e2), float(c @ e1))
        out[i] = (ang * math.cos(gamma), ang * math.sin(gamma))
        if ang > 1e-12:
            axis = np.cross(e3, c)
            axis /= np.linalg.norm(axis)
            e1 = _transport(_rotate(e1, axis, ang), c)
        e3 = c
    if problem.dim == 2:
        return out[:, 0]    # e1 = left normal: the first component is the signed bend
    return out
