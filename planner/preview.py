"""Plan previews, FTL animations and execution reports (matplotlib, Agg backend only).

This is the only plotting module of the project: the core modules never import
matplotlib.  Everything here reads file-unit data (a plan dict in the DESIGN.md
shape: mm, deg, mN, s), a :class:`planner.problem.Problem` (SI, converted to mm
here, at the plot edge, with :mod:`planner.units`) and journal records, and
builds figures without a display (``matplotlib.figure.Figure`` with an Agg
canvas; no pyplot state, so nothing leaks between calls).

Public API
----------
- :func:`build_preview` (plan, problem, ...) -> (Figure, FigureManifest): the one
  figure from which a user judges a plan.
- :func:`save_preview` (..., path) -> FigureManifest: the same, written atomically.
- :func:`animate_plan` (plan, problem, path) -> FigureManifest: a GIF of the FTL
  cycles with the swept area (paper Fig. 3 D).
- :func:`build_report` / :func:`save_report`: force traces per checkpoint from an
  execution journal (paper Fig. 5) and the paper-style force table (Table II).

Every builder returns a :class:`FigureManifest` listing what it drew (axes and
titles, checkpoints, limit lines, legend entries), so tests can check content.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: this module never opens a window

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from . import units  # noqa: E402
from .fileio import atomic_path  # noqa: E402

#: Colours of the paper's Table II: green for FJM-assisted, red for tendon-only.
FJM_COLOUR = "#009901"
TDCR_COLOUR = "#CB0000"
MODE_LABELS = {"fjm": "FJM-assisted", "tdcr": "tendon-only"}
MODE_COLOURS = {"fjm": FJM_COLOUR, "tdcr": TDCR_COLOUR}
PHASES = ("phase1", "phase2", "phase3")
PHASE_LABELS = {"phase1": "I", "phase2": "II", "phase3": "III"}
WALL_COLOUR = "#4d4d4d"
MATERIAL_COLOUR = "#d9d4cc"
OBSTACLE_COLOUR = "#8c6d46"
CHECKPOINT_COLOUR = "#1f5fbf"


@dataclass(frozen=True)
class FigureManifest:
    """What a builder drew, for tests and for ``--json`` style summaries.

    axes: panel key -> title (e.g. ``{"workspace": "...", "bends": "..."}``).
    checkpoints: names of the checkpoints drawn and labelled (every view).
    limit_lines_deg: the bend-limit lines drawn in the bends panel (deg).
    legends: panel key -> legend entry labels.
    body_steps: the FTL steps (segments inside the workspace) at which the body is drawn.
    modes: the prediction modes shown in the force panel (``fjm``, ``tdcr``).
    views: the workspace projections drawn (``"x-y"``, ``"x-z"`` ...).
    notes: what could not be drawn and why (never silently dropped).
    frames: number of animation frames (0 for still figures).
    table: the rows of a paper-style table drawn in the figure (report).
    """

    kind: str
    axes: dict = field(default_factory=dict)
    checkpoints: tuple = ()
    limit_lines_deg: tuple = ()
    legends: dict = field(default_factory=dict)
    body_steps: tuple = ()
    modes: tuple = ()
    views: tuple = ()
    notes: tuple = ()
    frames: int = 0
    table: tuple = ()

    def to_json(self) -> dict:
        """The manifest as plain JSON types."""
        return {
            "kind": self.kind, "axes": dict(self.axes), "checkpoints": list(self.checkpoints),
            "limit_lines_deg": list(self.limit_lines_deg),
            "legends": {k: list(v) for k, v in self.legends.items()},
            "body_steps": list(self.body_steps), "modes": list(self.modes),
            "views": list(self.views), "notes": list(self.notes), "frames": self.frames,
            "table": [list(r) for r in self.table],
        }


# --------------------------------------------------------------------------- helpers
def _mm(x) -> np.ndarray:
    return np.asarray(units.m_to_mm(np.asarray(x, dtype=float)), dtype=float)


def _new_figure(width_in: float, height_in: float, dpi: int = 100) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def atomic_savefig(fig: Figure, path: str | os.PathLike, **kwargs) -> Path:
    """Save ``fig`` to ``path`` through a temp file in the same directory and a rename
    (:func:`planner.fileio.atomic_path`).

    The format follows the suffix of ``path`` (png, pdf, svg).  Never leaves a
    half-written file behind.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **kwargs)
    return path


def _view_axes(problem, points_mm: np.ndarray | None) -> list[tuple[str, int, int]]:
    """Which projections to draw: [(label, i, j)] of world axes indices.

    2D problems: the x-y plane.  3D problems: the two orthogonal views that show
    the most of the route (the planes of the two largest extents, then the third).
    """
    if getattr(problem, "dim", 2) == 2:
        return [("x-y", 0, 1)]
    pts = points_mm
    if pts is None or len(pts) < 2:
        pts = np.vstack([_mm(c.points) for c in problem.channels]) if problem.channels else None
    names = "xyz"
    if pts is None:
        order = [0, 1, 2]
    else:
        ext = np.ptp(np.asarray(pts)[:, :3], axis=0)
        order = list(np.argsort(-ext))
    a, b, c = (int(k) for k in order)
    v1 = tuple(sorted((a, b)))
    v2 = tuple(sorted((a, c)))
    return [(f"{names[v1[0]]}-{names[v1[1]]}", *v1), (f"{names[v2[0]]}-{names[v2[1]]}", *v2)]


def _perp2(t: np.ndarray) -> np.ndarray:
    """Left normals of 2D directions t (M,2), normalised (zero-safe)."""
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    norm[norm < 1e-12] = 1.0
    return n / norm


def _segment_polygon(a: np.ndarray, b: np.ndarray, half_width: float) -> np.ndarray:
    """Corners (4,2) of a rectangle of the given half width around segment a->b (2D)."""
    t = b - a
    L = float(np.hypot(*t))
    if L < 1e-12:
        t = np.array([1.0, 0.0])
    else:
        t = t / L
    n = np.array([-t[1], t[0]]) * half_width
    return np.array([a + n, b + n, b - n, a - n])


# --------------------------------------------------------------------------- plan access
def plan_points_mm(plan: Mapping) -> np.ndarray:
    """Joint contact points (n+1, 3) in mm from ``plan['path']['points_mm']`` (2D -> z = 0)."""
    pts = np.asarray(plan.get("path", {}).get("points_mm", []), dtype=float)
    if pts.ndim != 2 or len(pts) == 0:
        return np.zeros((0, 3))
    if pts.shape[1] == 2:
        pts = np.hstack([pts, np.zeros((len(pts), 1))])
    return pts[:, :3]


def plan_joints_deg(plan: Mapping, dim: int = 2) -> tuple[np.ndarray, np.ndarray, bool]:
    """(bend (n,), twist (n,), signed) in degrees from ``plan['path']['joints']``.

    For 2D plans the bend is returned signed (> 0 left turn, per
    docs/conventions.md: twist 0 -> +, twist 180 -> -) and ``signed`` is True.
    """
    joints = plan.get("path", {}).get("joints", []) or []
    bend = np.array([float(j.get("bend_deg", 0.0)) for j in joints], dtype=float)
    twist = np.array([float(j.get("twist_deg", 0.0)) for j in joints], dtype=float)
    if dim == 2:
        sign = np.where(np.cos(np.deg2rad(twist)) < 0, -1.0, 1.0)
        return bend * sign, twist, True
    return bend, twist, False


def plan_cycles(plan: Mapping) -> list[dict]:
    """Cycles as dicts with ``segments`` (int) and ``fjm_order`` (list), whatever the key names."""
    out = []
    for c in plan.get("cycles", []) or []:
        if not isinstance(c, Mapping):
            continue
        seg = c.get("segments", c.get("joints_advanced", c.get("segments_advanced", 1)))
        order = c.get("fjm_order", c.get("order", []))
        d = dict(c)
        d["segments"] = int(seg)
        d["fjm_order"] = list(order or [])
        out.append(d)
    return out


def body_steps(plan: Mapping) -> list[int]:
    """Cumulative number of path slots occupied after each cycle (one entry per cycle).

    Falls back to the full path when the plan has no cycles.
    """
    n = max(len(plan_points_mm(plan)) - 1, 0)
    steps, k = [], 0
    for c in plan_cycles(plan):
        k = min(n, k + c["segments"])
        steps.append(k)
    return steps or ([n] if n else [])


def plan_predictions(plan: Mapping) -> dict[str, dict]:
    """Predictions per mode from ``plan['predicted']``: mode -> {forces_mN, metrics, strategy}.

    Accepts ``predicted`` as one prediction (with ``mode``), a dict keyed by mode
    (``{"fjm": {...}, "tdcr": {...}}``), a list of predictions, or a prediction
    with a ``tendon_only`` / ``baseline`` / ``tdcr`` / ``compare`` entry for the other
    mode (``planner.planfile.plan_add_optimized`` writes ``predicted.tendon_only``).
    Entries without a ``forces_mN`` table (e.g. 3D: "unavailable") are skipped.
    """
    pred = plan.get("predicted")
    out: dict[str, dict] = {}

    def add(p, default_mode=None):
        if not isinstance(p, Mapping):
            return
        mode = p.get("mode", default_mode)
        if mode in ("fjm", "tdcr") and isinstance(p.get("forces_mN"), Mapping):
            out.setdefault(mode, dict(p))
        for key in ("tendon_only", "baseline", "tdcr", "fjm", "compare", "other"):
            sub = p.get(key)
            if isinstance(sub, Mapping):
                add(sub, {"fjm": "fjm", "tdcr": "tdcr", "tendon_only": "tdcr"}.get(key))
            elif isinstance(sub, list):
                for s in sub:
                    add(s)

    if isinstance(pred, list):
        for p in pred:
            add(p)
    else:
        add(pred, None)
    return out


def schedule_duration_s(plan: Mapping, jam_switch_time_s: float | None = None) -> float | None:
    """Duration of the plan's schedule, s.

    Uses an explicit ``duration_s`` (plan top level, ``schedule_info`` or
    ``predicted``) when present, else sums the schedule's commands: ``duration`` /
    ``duration_s`` / ``seconds`` fields, and ``jam_switch_time_s`` (robot, default
    2 s) per Jam/Release.  None if the plan has no schedule.
    """
    for holder in (plan, plan.get("execution") or {}, plan.get("schedule_info") or {},
                   plan.get("predicted") or {}):
        if isinstance(holder, Mapping) and isinstance(holder.get("duration_s"), (int, float)):
            return float(holder["duration_s"])
    sched = plan.get("schedule")
    if isinstance(sched, Mapping):
        if isinstance(sched.get("duration_s"), (int, float)):
            return float(sched["duration_s"])
        sched = sched.get("commands")
    if not isinstance(sched, list) or not sched:
        return None
    try:  # the board's own timing model (speed limits, vacuum switching) for this robot
        from hw.commands import schedule_from_json

        from .robot import RobotSpec
        from .schedule import schedule_duration
        spec = RobotSpec.from_mm_dict(plan.get("robot") or {})
        return float(schedule_duration(schedule_from_json(sched), spec))
    except Exception:  # noqa: BLE001 - fall back to the fields' sum below
        pass
    if jam_switch_time_s is None:
        jam_switch_time_s = float((plan.get("robot") or {}).get("jam_switch_time_s", 2.0))
    total = 0.0
    for cmd in sched:
        if not isinstance(cmd, Mapping):
            continue
        op = str(cmd.get("op", cmd.get("type", cmd.get("cmd", "")))).lower()
        for key in ("duration_s", "duration", "seconds"):
            if isinstance(cmd.get(key), (int, float)):
                total += float(cmd[key])
                break
        else:
            if op in ("jam", "release"):
                total += jam_switch_time_s
    return total


def _fmt_force(v) -> str:
    if v is None:
        return "–"
    if float(v) == 0.0:
        return "NT"
    return f"{float(v):.0f}"


# --------------------------------------------------------------------------- workspace drawing
def _sdf_grid(problem, lo, hi, i, j, plane_value, resolution):
    """Signed distance (mm) on a grid over [lo, hi] in the (i, j) plane, or None."""
    try:
        from .geometry import signed_distance
    except Exception:  # pragma: no cover - geometry not built yet
        return None
    nx = max(40, int(resolution * (hi[0] - lo[0]) / max(hi[0] - lo[0], hi[1] - lo[1])))
    ny = max(40, int(resolution * (hi[1] - lo[1]) / max(hi[0] - lo[0], hi[1] - lo[1])))
    xs = np.linspace(lo[0], hi[0], nx)
    ys = np.linspace(lo[1], hi[1], ny)
    X, Y = np.meshgrid(xs, ys)
    P = np.zeros((X.size, 3))
    P[:, :] = plane_value
    P[:, i] = X.ravel()
    P[:, j] = Y.ravel()
    try:
        d = np.asarray(signed_distance(problem, units.mm_to_m(P)), dtype=float)
    except Exception:
        return None
    return X, Y, _mm(d).reshape(X.shape)


def _draw_channels(ax, problem, i, j, legend: dict) -> None:
    for ch in getattr(problem, "channels", ()) or ():
        p = _mm(ch.points)[:, [i, j]]
        t = np.asarray(ch.tangents, dtype=float)[:, [i, j]]
        r = _mm(np.broadcast_to(np.asarray(ch.radius, dtype=float), (len(p),)))
        # In a projection the tube's silhouette is offset along the in-plane normal.
        nrm = _perp2(t)
        left, right = p + nrm * r[:, None], p - nrm * r[:, None]
        ax.add_patch(Polygon(np.vstack([left, right[::-1]]), closed=True, facecolor="white",
                             edgecolor="none", zorder=1))
        lab = "channel wall" if "channel wall" not in legend else None
        ax.plot(left[:, 0], left[:, 1], color=WALL_COLOUR, lw=1.6, zorder=3, label=lab)
        legend.setdefault("channel wall", True)
        ax.plot(right[:, 0], right[:, 1], color=WALL_COLOUR, lw=1.6, zorder=3)
        lab = "channel centre line" if "channel centre line" not in legend else None
        ax.plot(p[:, 0], p[:, 1], color="#999999", lw=0.8, ls=(0, (4, 3)), zorder=2, label=lab)
        legend.setdefault("channel centre line", True)


def _obstacle_outline(ob, i, j):
    """Projected outline (K,2) mm of a :class:`planner.problem.Solid` in the (i, j) view.

    Spheres, boxes, cylinders, capsules and rings are exact silhouettes (convex
    hulls of dense surface samples); meshes and prisms are drawn face by face
    (:func:`_solid_faces`).  None if the kind is unknown.
    """
    kind = str(getattr(ob, "kind", "")).lower()
    ang = np.linspace(0, 2 * np.pi, 72)
    c = _mm(getattr(ob, "center", np.zeros(3)))
    R = np.asarray(getattr(ob, "rotation", np.eye(3)), dtype=float)
    r = float(_mm(getattr(ob, "radius", 0.0)))
    circle = np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1)
    if kind == "sphere":
        pts = np.vstack([c + r * np.roll(circle, k, axis=1) for k in range(3)])
    elif kind == "box":
        h = _mm(ob.half_extents)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        pts = c + (corners * h) @ R.T
    elif kind == "cylinder":
        hl = float(_mm(getattr(ob, "half_length", 0.0)))
        rim = (r * circle) @ R.T
        pts = np.vstack([c + rim + hl * R[:, 2], c + rim - hl * R[:, 2]])
    elif kind == "capsule":
        a, b = _mm(ob.a), _mm(ob.b)
        pts = np.vstack([e + r * np.roll(circle, k, axis=1) for e in (a, b) for k in range(3)])
    elif kind == "mesh" and getattr(ob, "triangles", None) is not None:
        pts = _mm(np.asarray(ob.triangles).reshape(-1, 3))
    else:
        return None
    return _convex_hull(pts[:, [i, j]])


def _solid_faces(ob, i, j) -> list[np.ndarray] | None:
    """Projected faces [(K,2) mm] of a mesh or prism solid (None for other kinds).

    The union of a closed solid's projected faces is exactly its projection, so filling
    every face (no edges) draws non-convex solids correctly in any view.
    """
    kind = str(getattr(ob, "kind", "")).lower()
    if kind == "mesh" and getattr(ob, "triangles", None) is not None:
        tri = _mm(np.asarray(ob.triangles))
        return [t[:, [i, j]] for t in tri]
    if kind == "prism" and getattr(ob, "polygon", None) is not None:
        poly = np.asarray(ob.polygon, dtype=float)
        c = np.asarray(ob.center, dtype=float)
        R = np.asarray(ob.rotation, dtype=float)
        h = float(ob.half_length)
        top = _mm(c + np.column_stack([poly, np.full(len(poly), h)]) @ R.T)[:, [i, j]]
        bot = _mm(c + np.column_stack([poly, np.full(len(poly), -h)]) @ R.T)[:, [i, j]]
        faces = [top, bot]
        for k in range(len(poly)):
            m = (k + 1) % len(poly)
            faces.append(np.array([top[k], top[m], bot[m], bot[k]]))
        return faces
    return None


def _convex_hull(p: np.ndarray) -> np.ndarray:
    """Convex hull (monotone chain) of 2D points (K,2)."""
    pts = sorted(map(tuple, np.round(p, 9)))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


def _draw_ring(ax, centre_mm, axis, inner_r_mm, half_thick_mm, i, j, colour, label,
               wall_mm=3.0):
    """Draw a ring (annulus of the given inner radius around ``axis``) in the (i, j) view.

    Seen edge-on it is two bars across the route; seen along its axis, a circle.
    Returns the in-view unit normal used to place a label.
    """
    c = np.asarray(centre_mm, dtype=float)
    a2 = np.asarray(axis, dtype=float)[[i, j]]
    r = float(inner_r_mm)
    if np.linalg.norm(a2) < 0.3:  # axis (nearly) along the view direction: a circle
        ang = np.linspace(0, 2 * np.pi, 48)
        ax.plot(c[i] + r * np.cos(ang), c[j] + r * np.sin(ang), color=colour, lw=2.5, zorder=6,
                label=label)
        return np.array([0.0, 1.0])
    a2 = a2 / np.linalg.norm(a2)
    n = np.array([-a2[1], a2[0]])
    h = max(float(half_thick_mm), 0.75)
    for q, sgn in enumerate((1, -1)):
        base = c[[i, j]] + sgn * n * r
        pad = sgn * n * wall_mm
        poly = np.array([base - a2 * h, base + a2 * h, base + a2 * h + pad, base - a2 * h + pad])
        ax.add_patch(Polygon(poly, closed=True, facecolor=colour, edgecolor="none", zorder=6,
                             label=label if q == 0 else None))
    ax.plot(*(np.array([c[[i, j]] - n * r, c[[i, j]] + n * r]).T), color=colour, lw=0.8,
            ls=":", zorder=6)
    return n


def _draw_checkpoints(ax, problem, i, j, legend: dict, label_offset: float,
                      bounds: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
    """Draw and label every checkpoint ring; returns the names drawn (file order)."""
    drawn = []
    for q, cp in enumerate(getattr(problem, "checkpoints", ()) or ()):
        c = _mm(cp.position)
        r = float(_mm(cp.inner_radius))
        lab = None if "checkpoint" in legend else "checkpoint ring (force sensor)"
        legend.setdefault("checkpoint", True)
        n = _draw_ring(ax, c, cp.axis, r, 0.5 * float(_mm(getattr(cp, "thickness", 0.003))),
                       i, j, CHECKPOINT_COLOUR, lab)
        # Label on alternating sides so that neighbouring labels do not collide.
        side = 1.0 if q % 2 == 0 else -1.0
        tip = c[[i, j]] + side * n * (r + label_offset)
        if bounds is not None:  # keep the label inside the axes
            lo, hi = bounds
            pad = 0.06 * (hi - lo)
            if np.any(tip < lo + pad) or np.any(tip > hi - pad):
                side = -side
                tip = c[[i, j]] + side * n * (r + label_offset)
            tip = np.clip(tip, lo + pad, hi - pad)
        ax.annotate(str(cp.name), xy=c[[i, j]] + side * n * (r + 3.0), xytext=tip,
                    ha="center", va="center", fontsize=9, color=CHECKPOINT_COLOUR,
                    fontweight="bold", zorder=9,
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec=CHECKPOINT_COLOUR, lw=0.8),
                    arrowprops=dict(arrowstyle="-", color=CHECKPOINT_COLOUR, lw=0.8))
        drawn.append(str(cp.name))
    return drawn


def _draw_body(ax, pts2: np.ndarray, upto: int, n_seg: int, half_width: float, colour,
               alpha: float, label: str | None, zorder: int = 5, edge=True) -> None:
    """Draw the body occupying path slots [max(0, upto - n_seg), upto) as segment rectangles."""
    first = max(0, upto - n_seg)
    for k in range(first, upto):
        poly = _segment_polygon(pts2[k], pts2[k + 1], half_width)
        ax.add_patch(Polygon(poly, closed=True, facecolor=colour, alpha=alpha,
                             edgecolor="black" if edge else "none", lw=0.4, zorder=zorder,
                             label=label if k == first else None))


def _bounds(arrs: Sequence[np.ndarray], pad: float) -> tuple[np.ndarray, np.ndarray]:
    allp = np.vstack([a for a in arrs if a is not None and len(a)])
    lo, hi = allp.min(axis=0) - pad, allp.max(axis=0) + pad
    return lo, hi


def draw_workspace(ax, problem, plan: Mapping, view: tuple[str, int, int], *,
                   steps: Sequence[int] | None = None, shade_material: bool = True,
                   bodies: Mapping[str, np.ndarray] | None = None) -> dict:
    """Draw walls, obstacles, checkpoints, goal, path and the body at ``steps`` on ``ax``.

    view: (label, i, j): world axes shown horizontally (i) and vertically (j).
    bodies: mode -> predicted body axis at the end of the execution ((K, 2|3) m, e.g.
        the last state of ``planner.mechanics.simulate``), drawn dashed per mode.
    Returns {"checkpoints": [names], "legend": [labels], "notes": [...]}.
    """
    label, i, j = view
    notes: list[str] = []
    legend: dict = {}
    pts = plan_points_mm(plan)
    pts2 = pts[:, [i, j]] if len(pts) else np.zeros((0, 2))
    spec = getattr(problem, "robot", None)
    half_width = float(_mm(spec.radius)) if spec is not None else 7.5
    n_seg = int(spec.segment_count) if spec is not None else max(len(pts) - 1, 1)

    chan_pts = [_mm(c.points)[:, [i, j]] for c in getattr(problem, "channels", ()) or ()]
    cp_pts = [_mm(np.atleast_2d(cp.position))[:, [i, j]] for cp in problem.checkpoints]
    extra = []
    goal = getattr(problem, "goal", None)
    if goal is not None:
        extra.append(_mm(np.atleast_2d(goal.position))[:, [i, j]])
    entry = getattr(problem, "entry", None)
    if entry is not None:
        extra.append(_mm(np.atleast_2d(entry.position))[:, [i, j]])
    outlines, rings, faced = [], [], []
    for group, colour in ((getattr(problem, "chambers", ()) or (), None),
                          (getattr(problem, "obstacles", ()) or (), OBSTACLE_COLOUR)):
        for ob in group:
            kind = str(getattr(ob, "kind", "")).lower()
            if kind == "ring" and colour is not None:
                rings.append(ob)
                continue
            faces = _solid_faces(ob, i, j)
            if faces is not None:
                faced.append((faces, colour))
                extra.append(np.vstack(faces))
                continue
            o = _obstacle_outline(ob, i, j)
            if o is None:
                notes.append(f"could not outline {kind or type(ob).__name__} "
                             f"'{getattr(ob, 'name', '')}' in view {label}")
            else:
                outlines.append((o, colour))
    lo, hi = _bounds([pts2, *chan_pts, *cp_pts, *extra, *(o for o, _ in outlines)], pad=15.0)

    # Material: grey background; free space drawn white on top (tube interiors, chambers).
    ax.set_facecolor(MATERIAL_COLOUR)
    if getattr(problem, "dim", 2) == 2 and shade_material:
        grid = _sdf_grid(problem, lo, hi, i, j, 0.0, resolution=360)
        if grid is not None:
            X, Y, D = grid
            ax.contourf(X, Y, D, levels=[0.0, max(float(D.max()), 1e-6) + 1.0],
                        colors=["white"], zorder=0.5)
            ax.contour(X, Y, D, levels=[0.0], colors=[WALL_COLOUR], linewidths=1.6, zorder=3)
    _draw_channels(ax, problem, i, j, legend)
    # 3D projections: obstacles may lie in front of or behind the body; a light colour
    # under an opaque body keeps both readable.
    obstacle_colour = OBSTACLE_COLOUR if getattr(problem, "dim", 2) == 2 else "#cdb79e"
    for o, colour in outlines:
        if colour is None:  # chamber: free space
            ax.add_patch(Polygon(o, closed=True, facecolor="white", edgecolor=WALL_COLOUR,
                                 lw=1.2, zorder=1.2,
                                 label=None if "chamber" in legend else "chamber"))
            legend.setdefault("chamber", True)
        else:
            ax.add_patch(Polygon(o, closed=True, facecolor=obstacle_colour, edgecolor="black",
                                 lw=0.8, hatch="///", zorder=4,
                                 label=None if "obstacle" in legend else "obstacle"))
            legend.setdefault("obstacle", True)

    from matplotlib.collections import PolyCollection
    for faces, colour in faced:
        key = "chamber" if colour is None else "obstacle"
        ax.add_collection(PolyCollection(
            faces, facecolors="white" if colour is None else obstacle_colour, edgecolors="none",
            zorder=1.2 if colour is None else 4, label=None if key in legend else key))
        legend.setdefault(key, True)
    for ob in rings:
        lab = None if "ring obstacle" in legend else "ring obstacle"
        legend.setdefault("ring obstacle", True)
        _draw_ring(ax, _mm(ob.center), np.asarray(ob.rotation)[:, 2], float(_mm(ob.radius)),
                   float(_mm(ob.half_length)), i, j, OBSTACLE_COLOUR, lab)

    label_offset = 0.08 * float(max(hi - lo))
    drawn = _draw_checkpoints(ax, problem, i, j, legend, label_offset, bounds=(lo, hi))

    # The body at the end of the plan (filled), the head segment at the end of each
    # chosen FTL step (outlined and numbered), then the path on top.  In ideal FTL
    # every intermediate body is a prefix of the final one, so the heads are what
    # differ between steps.
    steps = list(steps if steps is not None else body_steps(plan))
    if len(pts2) >= 2 and steps:
        import matplotlib as mpl
        m = steps[-1]
        _draw_body(ax, pts2, m, n_seg, half_width, "#9aa7b8",
                   0.85 if getattr(problem, "dim", 2) == 2 else 1.0,
                   f"body at the end ({m} segments)", zorder=5)
        cmap = mpl.colormaps["plasma"]
        for q, mk in enumerate(steps):
            if mk < 1:
                continue
            col = cmap(0.1 + 0.75 * q / max(len(steps) - 1, 1))
            poly = _segment_polygon(pts2[mk - 1], pts2[mk], half_width)
            lab = None if "head" in legend else "head segment after FTL cycle k (numbered)"
            legend.setdefault("head", True)
            ax.add_patch(Polygon(poly, closed=True, facecolor="none", edgecolor=col, lw=1.8,
                                 zorder=6.5, label=lab))
            every = max(1, math.ceil(len(steps) / 12))
            if q % every == 0 or q == len(steps) - 1:
                ctr = 0.5 * (pts2[mk - 1] + pts2[mk])
                tvec = pts2[mk] - pts2[mk - 1]
                nv = np.array([-tvec[1], tvec[0]]) / max(np.hypot(*tvec), 1e-9)
                pos = ctr + nv * (half_width + 4.5) * (1 if q % 2 == 0 else -1)
                ax.text(*pos, str(q + 1), fontsize=7, ha="center", va="center", color=col,
                        fontweight="bold", zorder=9,
                        bbox=dict(boxstyle="circle,pad=0.15", fc="white", ec=col, lw=0.6))
        ax.plot(pts2[:, 0], pts2[:, 1], "-o", color="#d62728", lw=1.4, ms=3, zorder=7,
                label="planned path (joint points)")
        legend.setdefault("planned path", True)
        for mode, b in (bodies or {}).items():
            b = _mm(np.asarray(b, dtype=float))
            if b.ndim != 2 or len(b) < 2:
                continue
            b2 = b[:, [i, j]] if b.shape[1] >= 3 else (b[:, :2] if (i, j) == (0, 1) else None)
            if b2 is None:
                continue
            ax.plot(b2[:, 0], b2[:, 1], ls=(0, (5, 2)), lw=1.6, zorder=7.5,
                    color={"fjm": "#0b6e0b", "tdcr": "#8b0000"}.get(mode, "black"),
                    label=f"predicted body axis at the end, {MODE_LABELS.get(mode, mode)}")
    elif len(pts2) < 2:
        notes.append("plan has no path points")

    if entry is not None:
        e = _mm(entry.position)[[i, j]]
        d = np.asarray(entry.direction, dtype=float)[[i, j]]
        ax.annotate("", xy=e + 12 * d, xytext=e - 8 * d, zorder=8,
                    arrowprops=dict(arrowstyle="-|>", color="black", lw=1.5))
        ax.plot(*e, marker="s", color="black", ms=5, zorder=8, label="entry")
    if goal is not None:
        g = _mm(goal.position)[[i, j]]
        tol = float(_mm(getattr(goal, "tolerance", 0.0)))
        ax.plot(*g, marker="*", color="#ff7f0e", ms=14, mec="black", zorder=9,
                label=f"goal (± {tol:.1f} mm)")
        if tol > 0:
            ang = np.linspace(0, 2 * np.pi, 48)
            ax.plot(g[0] + tol * np.cos(ang), g[1] + tol * np.sin(ang), color="#ff7f0e",
                    lw=1.0, zorder=9)

    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"{'xyz'[i]} (mm)")
    ax.set_ylabel(f"{'xyz'[j]} (mm)")
    ax.grid(True, color="white", lw=0.5, alpha=0.6)
    handles, labels = ax.get_legend_handles_labels()
    return {"checkpoints": drawn, "legend": labels, "handles": handles, "notes": notes}


# --------------------------------------------------------------------------- panels
def draw_bends(ax, plan: Mapping, problem, legend_cols: int = 3) -> dict:
    """Per-joint bend bars against the 10 deg (gentle) and 15 deg (maximum) limit lines.

    2D plans: signed bends with lines at ±10 and ±15 deg.  3D: magnitudes with
    the twist printed above each bar.  Returns {"limit_lines_deg", "legend"}.
    """
    dim = getattr(problem, "dim", 2)
    bend, twist, signed = plan_joints_deg(plan, dim)
    spec = getattr(problem, "robot", None)
    gentle = units.rad_to_deg(spec.bend_limit_gentle) if spec is not None else 10.0
    sharp = units.rad_to_deg(spec.bend_limit_max) if spec is not None else 15.0
    mode = getattr(problem, "bend_mode", "gentle")
    allowed = sharp if mode == "sharp" else gentle
    x = np.arange(1, len(bend) + 1)
    over = np.abs(bend) > allowed + 1e-6
    colours = np.where(over, "#d62728", "#4c72b0")
    ax.bar(x, bend, color=colours, width=0.7, zorder=3,
           label=f"joint bend ({'signed, + = left' if signed else 'magnitude'})")
    if over.any():
        ax.bar([], [], color="#d62728", label=f"over the {allowed:.0f}° limit of this problem")
    lines = []
    for val, style, lab in ((gentle, "--", f"standard limit {gentle:.0f}° (gentle)"),
                            (sharp, "-", f"maximum {sharp:.0f}° (sharp)")):
        ax.axhline(val, color="#555555" if style == "--" else "#d62728", ls=style, lw=1.2,
                   zorder=2, label=lab)
        lines.append(float(val))
        if signed:
            ax.axhline(-val, color="#555555" if style == "--" else "#d62728", ls=style, lw=1.2,
                       zorder=2)
            lines.append(-float(val))
    if not signed and len(bend):
        for xi, b, t in zip(x, bend, twist, strict=True):
            if b > 0.05:
                ax.text(xi, b + 0.4, f"{t:.0f}°", ha="center", va="bottom", fontsize=7,
                        rotation=90, color="#333333")
    ax.axhline(0, color="black", lw=0.6)
    top = max(sharp * 1.2, float(np.abs(bend).max() * 1.1) if len(bend) else 0)
    room = top * (0.55 if legend_cols < 3 else 0.4)  # headroom for the legend above the lines
    ax.set_ylim(-top if signed else 0, top + room + (0 if signed else 3))
    ax.set_xlim(0.3, max(len(bend), 1) + 0.7)
    ax.set_xticks(x if len(x) <= 24 else x[::2])
    ax.set_xlabel("joint (1 = entry)", labelpad=1)
    ax.set_ylabel("bend (°)" + ("" if signed else "; twist printed above"))
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=7.5, loc="upper center", ncol=legend_cols, framealpha=0.9)
    _, labels = ax.get_legend_handles_labels()
    return {"limit_lines_deg": lines, "legend": labels}


def draw_forces(ax, predictions: Mapping[str, Mapping], checkpoint_names: Sequence[str],
                missing: str | None = None) -> dict:
    """Grouped bars: predicted force (mN) per checkpoint and phase, one bar per mode.

    ``predictions``: mode -> {"forces_mN": {checkpoint: {phase1..3: mN|None}}}.
    A ``None`` cell is printed "–" (no segment passed in that phase), a 0 "NT"
    (no touch), as in the paper's Table II.  ``missing``: why a mode is absent (printed
    in the panel).  Returns {"modes", "legend", "checkpoints"}.
    """
    modes = [m for m in ("fjm", "tdcr") if m in predictions]
    names = list(checkpoint_names)
    for m in modes:
        for cp in (predictions[m].get("forces_mN") or {}):
            if cp not in names:
                names.append(cp)
    n_groups = len(names) * len(PHASES)
    width = 0.8 / max(len(modes), 1)
    vmax = 0.0
    for m in modes:
        for cp in names:
            for ph in PHASES:
                v = ((predictions[m].get("forces_mN") or {}).get(cp) or {}).get(ph)
                if v is not None:
                    vmax = max(vmax, float(v))
    vmax = vmax or 1.0
    for q, m in enumerate(modes):
        table = predictions[m].get("forces_mN") or {}
        xs, hs, texts = [], [], []
        for g, (cp, ph) in enumerate((cp, ph) for cp in names for ph in PHASES):
            v = (table.get(cp) or {}).get(ph)
            x = g + (q - (len(modes) - 1) / 2) * width
            xs.append(x)
            hs.append(0.0 if v is None else float(v))
            texts.append((x, _fmt_force(v), 0.0 if v is None else float(v)))
        strat = predictions[m].get("strategy")
        lab = MODE_LABELS[m] + (f" ({strat})" if strat and m == "fjm" else "")
        ax.bar(xs, hs, width=width * 0.95, color=MODE_COLOURS[m], label=lab, zorder=3)
        for x, s, h in texts:
            ax.text(x, h + 0.015 * vmax, s, ha="center", va="bottom", fontsize=6.5,
                    rotation=90 if len(s) > 2 else 0, color=MODE_COLOURS[m])
    for k in range(1, len(names)):
        ax.axvline(k * len(PHASES) - 0.5, color="#888888", lw=0.8)
    ax.set_xticks(range(n_groups))
    ax.set_xticklabels([PHASE_LABELS[ph] for _ in names for ph in PHASES], fontsize=8)
    for k, cp in enumerate(names):
        ax.text((k + 0.5) * len(PHASES) - 0.5, 0.97, f"checkpoint '{cp}'",
                transform=ax.get_xaxis_transform(), ha="center", va="top", fontsize=9,
                fontweight="bold", color=CHECKPOINT_COLOUR)
    ax.set_xlim(-0.6, n_groups - 0.4)
    ax.set_ylim(0, vmax * 1.45)
    ax.set_ylabel("force (mN)")
    ax.set_xlabel("phase I / II / III per checkpoint  (– no segment passed, NT no touch)")
    ax.grid(True, axis="y", alpha=0.3)
    if not names:
        ax.text(0.5, 0.5, "this problem has no checkpoints (force-sensor rings)",
                transform=ax.transAxes, ha="center", va="center", fontsize=10, color="#555555")
        if missing:
            import textwrap
            ax.text(0.5, 0.38, "\n".join(textwrap.wrap(missing, 70)), transform=ax.transAxes,
                    ha="center", va="top", fontsize=8, color="#aa0000")
    elif modes:
        ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(0.0, 0.72))
    else:
        ax.text(0.5, 0.5, "no force prediction in this plan", transform=ax.transAxes,
                ha="center", va="center", fontsize=10, color="#aa0000")
    if missing and len(modes) < 2 and names:
        import textwrap
        ax.text(0.5, 0.38, "\n".join(textwrap.wrap(missing, 70)), transform=ax.transAxes,
                ha="center", va="top", fontsize=8, color="#aa0000")
    _, labels = ax.get_legend_handles_labels()
    return {"modes": modes, "legend": labels, "checkpoints": names}


def _info_lines(plan: Mapping, problem, predictions: Mapping[str, Mapping],
                width: int = 56) -> list[str]:
    cyc = plan_cycles(plan)
    dur = schedule_duration_s(plan)
    prob = plan.get("problem", {}) or {}
    lines = []
    sha = str(prob.get("sha256", ""))[:10]
    lines.append(f"problem: {prob.get('name', getattr(problem, 'name', '?'))}"
                 + (f"  (sha256 {sha}…)" if sha else ""))
    lines.append(f"bend mode: {getattr(problem, 'bend_mode', '?')}, "
                 f"{len(plan.get('path', {}).get('joints', []) or [])} joints, "
                 f"{len(cyc)} FTL cycles"
                 + (f", duration {dur:.0f} s ({dur / 60:.1f} min)" if dur is not None else ""))
    if cyc:
        parts = []
        for k, c in enumerate(cyc, 1):
            order = "".join(str(o) for o in c["fjm_order"]) or "-"
            parts.append(f"{k}:+{c['segments']}/{order}")
        text = "cycles (+segments/FJM order): "
        row = []
        for p in parts:
            row.append(p)
            if len(", ".join(row)) > width:
                lines.append(text + ", ".join(row[:-1]))
                text, row = "    ", [p]
        lines.append(text + ", ".join(row))
    for m in ("fjm", "tdcr"):
        p = predictions.get(m)
        if not p:
            continue
        vals = [v for cp in (p.get("forces_mN") or {}).values() for v in (cp or {}).values()
                if v is not None]
        met = p.get("metrics") or {}
        bits = [f"checkpoint peak {max(vals):.0f} mN" if vals else "no checkpoint forces"]
        if met.get("peak_wall_force_n") is not None:   # the optimiser's objective
            bits.append(f"wall peak {float(units.n_to_mn(float(met['peak_wall_force_n']))):.0f}"
                        " mN")
        if "lambda_ftl" in met and met["lambda_ftl"] is not None:
            bits.append(f"λ_FTL {float(met['lambda_ftl']):.2f}")
        if met.get("shape_deviation_pct") is not None:
            bits.append(f"shape dev. {float(met['shape_deviation_pct']):.1f} %")
        if met.get("tip_error_m") is not None:
            bits.append(f"tip error {float(units.m_to_mm(float(met['tip_error_m']))):.1f} mm")
        elif met.get("tip_error_mm") is not None:
            bits.append(f"tip error {float(met['tip_error_mm']):.1f} mm")
        lines.append(f"{MODE_LABELS[m]}: " + ", ".join(bits))
    sol = plan.get("solver") or {}
    bits = []
    for key, sub in sol.items():  # per-stage records: {"search": {planner, status, time_s}}
        if isinstance(sub, Mapping) and ("status" in sub or "time_s" in sub):
            name = sub.get("planner") or sub.get("name") or sub.get("solver") or ""
            t = sub.get("time_s", sub.get("total_time_s"))
            bits.append(f"{key} {name} {sub.get('status', '')}".replace("  ", " ").strip()
                        + (f" {float(t):.2f} s" if isinstance(t, (int, float)) else ""))
    if not bits and isinstance(sol.get("status"), str):
        bits.append(sol["status"])
    if bits:
        lines.append("solver: " + "; ".join(bits))
    return lines


# --------------------------------------------------------------------------- the preview
def build_preview(plan: Mapping, problem, *, compare: Mapping[str, Mapping] | None = None,
                  steps: Sequence[int] | None = None, title: str | None = None,
                  missing: str | None = None, bodies: Mapping[str, np.ndarray] | None = None
                  ) -> tuple[Figure, FigureManifest]:
    """Build the one-figure preview of a plan.

    plan: plan dict in the DESIGN.md shape (mm, deg, mN, s).
    problem: the :class:`planner.problem.Problem` it was planned for (SI).
    compare: extra predictions, mode -> {"forces_mN", "metrics", "strategy"}
        (e.g. the tendon-only simulation when the plan carries only its own mode);
        entries override nothing already in the plan.
    steps: FTL steps (segments inside the workspace) at which to mark the head;
        default one per cycle.
    missing: why a prediction is missing (e.g. the mechanics model's refusal), shown
        in the force panel.
    bodies: mode -> the predicted body axis at the end ((K, 2|3) m), drawn dashed in
        the workspace so the predicted shape can be compared with the plan.

    Panels: workspace (one view in 2D, two orthogonal views in 3D), joint bends
    with the 10°/15° limit lines, predicted force per checkpoint and phase
    (FJM-assisted vs tendon-only), and a text panel with cycles, duration,
    metrics and solver status.  Returns (Figure, FigureManifest).
    """
    predictions = plan_predictions(plan)
    for m, p in (compare or {}).items():
        predictions.setdefault(m, dict(p))
    pred_raw = plan.get("predicted")
    if missing is None and isinstance(pred_raw, Mapping) and pred_raw.get("note") \
            and len(predictions) < 2:
        missing = str(pred_raw["note"])
    pts = plan_points_mm(plan)
    views = _view_axes(problem, pts if len(pts) else None)
    dim = getattr(problem, "dim", 2)
    extents = []
    for _lab, i, j in views:
        allp = [pts[:, [i, j]]] if len(pts) else []
        allp += [_mm(c.points)[:, [i, j]] for c in problem.channels]
        e = np.ptp(np.vstack(allp), axis=0) + 30 if allp else np.array([1.0, 1.0])
        extents.append(float(e[1] / max(e[0], 1e-9)))
    aspect = extents[0]
    wide = dim == 2 and aspect < 0.75
    if wide:  # a wide workspace on top, the three panels below it
        fig = _new_figure(15.0, float(np.clip(10.0 * aspect + 4.2, 7.5, 10.5)))
        gs = fig.add_gridspec(2, 3, height_ratios=[max(aspect * 1.9, 0.8), 1.0],
                              width_ratios=[1.0, 1.0, 0.95])
        ws_axes = [fig.add_subplot(gs[0, :2])]
        ax_t = fig.add_subplot(gs[0, 2])
        ax_b = fig.add_subplot(gs[1, 0])
        ax_f = fig.add_subplot(gs[1, 1:])
    elif dim == 2:
        fig = _new_figure(15.0, 9.0)
        left = float(np.clip(1.3 / max(aspect, 1e-3), 0.33, 1.6))
        gs = fig.add_gridspec(3, 2, width_ratios=[left, 1.0], height_ratios=[1.0, 1.1, 1.05])
        ws_axes = [fig.add_subplot(gs[:, 0])]
    else:  # 3D: two projections side by side, the text panel under them
        ws_h = float(np.clip(4.6 * max(extents), 3.6, 7.0))
        fig = _new_figure(16.0, ws_h + 3.9)
        gs = fig.add_gridspec(2, 3, width_ratios=[1.0, 1.0, 1.15], height_ratios=[ws_h, 3.3])
        ws_axes = [fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])]
        ax_b = fig.add_subplot(gs[0, 2])
        ax_f = fig.add_subplot(gs[1, 2])
        ax_t = fig.add_subplot(gs[1, :2])
    if not wide and dim == 2:
        ax_b = fig.add_subplot(gs[0, -1])
        ax_f = fig.add_subplot(gs[1, -1])
        ax_t = fig.add_subplot(gs[2, -1])
    axes_titles = {}
    notes: list[str] = []
    cps_drawn: list[list[str]] = []
    ws_legend: list[str] = []
    handles_all, labels_all = [], []
    for ax, view in zip(ws_axes, views, strict=True):
        info = draw_workspace(ax, problem, plan, view, steps=steps, bodies=bodies)
        t = f"workspace, {view[0]} view" + (" (projection)" if dim == 3 else "")
        ax.set_title(t, fontsize=11)
        axes_titles[f"workspace:{view[0]}"] = t
        cps_drawn.append(info["checkpoints"])
        notes += info["notes"]
        for h, lab in zip(info["handles"], info["legend"], strict=True):
            if lab not in labels_all and not lab.startswith("_"):
                handles_all.append(h)
                labels_all.append(lab)
    ws_legend = labels_all
    # The workspace legend heads the text panel; the text follows below it (2D) or to its
    # right (3D), anchored to the legend's box so that they never overlap.
    ax_t.axis("off")
    leg = ax_t.legend(handles_all, labels_all, fontsize=8, loc="upper left",
                      ncol=1 if wide or dim == 3 else 2, framealpha=0.92,
                      title="workspace", title_fontsize=8, borderaxespad=0.0)

    binfo = draw_bends(ax_b, plan, problem, legend_cols=2)
    axes_titles["bends"] = "joint bends against the 10° / 15° limits"
    ax_b.set_title(axes_titles["bends"], fontsize=11)

    cp_names = [str(c.name) for c in problem.checkpoints]
    finfo = draw_forces(ax_f, predictions, cp_names, missing=missing)
    axes_titles["forces"] = "predicted wall force per checkpoint and phase"
    ax_f.set_title(axes_titles["forces"], fontsize=11)
    for m in ("fjm", "tdcr"):
        if m not in predictions:
            notes.append(f"no {MODE_LABELS[m]} prediction available")

    lines = _info_lines(plan, problem, predictions, width=40 if wide else 54)
    if dim == 3:
        ax_t.annotate("\n".join(lines), xy=(1.0, 1.0), xycoords=leg, xytext=(14, 0),
                      textcoords="offset points", ha="left", va="top", fontsize=9,
                      family="monospace")
    else:
        ax_t.annotate("\n".join(lines), xy=(0.0, 0.0), xycoords=leg, xytext=(0, -8),
                      textcoords="offset points", ha="left", va="top",
                      fontsize=8.5 if wide else 9, family="monospace")
    axes_titles["info"] = "cycles, duration and metrics"
    ax_t.set_title(axes_titles["info"], fontsize=11, loc="left")

    name = (plan.get("problem") or {}).get("name") or getattr(problem, "name", "plan")
    pred_main = next(iter(plan_predictions(plan).values()), {})
    sup = title or (f"Plan preview: {name} — {MODE_LABELS.get(pred_main.get('mode'), '')} "
                    f"{pred_main.get('strategy', '') or ''}".rstrip(" —"))
    fig.suptitle(sup, fontsize=13, fontweight="bold")
    axes_titles["figure"] = sup
    all_cps = tuple(cps_drawn[0]) if all(c == cps_drawn[0] for c in cps_drawn) else ()
    if any(c != cps_drawn[0] for c in cps_drawn):
        notes.append("checkpoints differ between views")
    manifest = FigureManifest(
        kind="preview", axes=axes_titles, checkpoints=all_cps,
        limit_lines_deg=tuple(binfo["limit_lines_deg"]),
        legends={"workspace": tuple(ws_legend), "bends": tuple(binfo["legend"]),
                 "forces": tuple(finfo["legend"])},
        body_steps=tuple(steps if steps is not None else body_steps(plan)),
        modes=tuple(finfo["modes"]), views=tuple(v[0] for v in views), notes=tuple(notes))
    return fig, manifest


def save_preview(plan: Mapping, problem, path: str | os.PathLike, *, dpi: int = 110,
                 **kwargs) -> FigureManifest:
    """Build the preview (see :func:`build_preview`) and write it atomically to ``path``."""
    fig, manifest = build_preview(plan, problem, **kwargs)
    atomic_savefig(fig, path, dpi=dpi, bbox_inches="tight", pad_inches=0.15)
    return manifest


# --------------------------------------------------------------------------- animation
def _resample_body(pts2: np.ndarray, s_tip: float, length: float, n: int = 120) -> np.ndarray:
    """Points (n,2) along the polyline pts2 from arc length max(0, s_tip-length) to s_tip."""
    seg = np.linalg.norm(np.diff(pts2, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a = max(0.0, s_tip - length)
    ss = np.linspace(a, min(s_tip, s[-1]), n)
    return np.stack([np.interp(ss, s, pts2[:, 0]), np.interp(ss, s, pts2[:, 1])], axis=1)


def _ribbon(centre: np.ndarray, half_width: float) -> np.ndarray:
    """Outline polygon of a ribbon of the given half width around a 2D polyline."""
    t = np.gradient(centre, axis=0)
    n = _perp2(t)
    return np.vstack([centre + half_width * n, (centre - half_width * n)[::-1]])


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def animate_plan(plan: Mapping, problem, path: str | os.PathLike, *, states=None,
                 fps: int = 5, frames_per_cycle: int = 4, max_frames: int = 36,
                 dpi: int = 72) -> FigureManifest:
    """Write a GIF of the plan's FTL cycles with the swept area (paper Fig. 3 D).

    Each frame shows the body (grey) and the area swept so far outside the current
    body (white on black, as in the paper); the title carries the cycle, the tip's
    route position and the running ratio λ_FTL = swept (white) / body (grey) area,
    rasterised at 0.5 mm.

    states: optional per-state bodies from the mechanics model: the records of
        ``planner.mechanics.simulate(...).steps`` (``points`` (K, 2|3) m, ``cycle``,
        ``kind``, ``tip_s``) or plain (K, 2|3) arrays in m.  Without them the bodies
        are the ideal follow-the-leader ones along the planned path (λ_FTL ≈ 0 up to
        the rasterisation).  Every state enters the swept area; at most ``max_frames``
        of them are drawn.
    Writes through a temp file and a rename; returns a manifest with ``frames`` and
    the final λ_FTL in ``notes[0]``.
    """
    from matplotlib.animation import PillowWriter
    from matplotlib.path import Path as MplPath

    path = Path(path)
    pts = plan_points_mm(plan)
    if len(pts) < 2:
        raise ValueError("the plan has no path to animate")
    views = _view_axes(problem, pts)
    _, i, j = views[0]
    pts2 = pts[:, [i, j]]
    spec = problem.robot
    hw = float(_mm(spec.radius))
    body_len = float(_mm(spec.segment_length)) * spec.segment_count
    seg = np.linalg.norm(np.diff(pts2, axis=0), axis=1)
    s_nodes = np.concatenate([[0.0], np.cumsum(seg)])
    steps = body_steps(plan)
    bodies: list[tuple[np.ndarray, str]] = []
    source = "ideal follow-the-leader bodies along the planned path"
    if states is not None:
        source = "mechanics model states"
        for k, st in enumerate(states):
            raw = np.asarray(getattr(st, "points", st), dtype=float)
            p = _mm(raw)
            p = p[:, [i, j]] if p.shape[1] >= 3 else p[:, :2]
            if len(p) < 2:
                continue
            p = _resample_body(p, _polyline_length(p), np.inf, n=max(40, 10 * len(p)))
            if hasattr(st, "cycle"):
                label = (f"cycle {int(st.cycle) + 1}: {getattr(st, 'kind', '')}, tip at "
                         f"{float(_mm(getattr(st, 'tip_s', 0.0))):.0f} mm")
            else:
                label = f"state {k + 1}"
            bodies.append((p, label))
    else:
        prev = 0
        for c, m in enumerate(steps, 1):
            for f in range(1, frames_per_cycle + 1):
                s_tip = s_nodes[prev] + (s_nodes[m] - s_nodes[prev]) * f / frames_per_cycle
                bodies.append((_resample_body(pts2, s_tip, body_len),
                               f"cycle {c}/{len(steps)}: tip at {s_tip:.0f} mm"))
            prev = m
    if not bodies:
        raise ValueError("no body states to animate")
    lo, hi = _bounds([pts2, *[b for b, _ in bodies]], pad=15.0)
    res = 0.5  # raster cell (mm) for the swept-area accounting
    gx = np.arange(lo[0], hi[0], res)
    gy = np.arange(lo[1], hi[1], res)
    swept = np.zeros((len(gy), len(gx)), dtype=bool)

    fig = _new_figure(6.4, 6.4 * min(1.6, max(0.6, (hi[1] - lo[1]) / (hi[0] - lo[0]))), dpi=dpi)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_facecolor("black")
    ax.set_xlabel(f"{'xyz'[i]} (mm)")
    ax.set_ylabel(f"{'xyz'[j]} (mm)")
    img = ax.imshow(np.zeros(swept.shape), extent=(lo[0], hi[0], lo[1], hi[1]),
                    origin="lower", cmap="gray", vmin=0, vmax=1, interpolation="nearest",
                    zorder=1)
    body_patch = Polygon(np.zeros((3, 2)), closed=True, facecolor="#808080", edgecolor="none",
                         zorder=2)
    ax.add_patch(body_patch)
    ax.plot(pts2[:, 0], pts2[:, 1], ":", color="#d62728", lw=1.0, zorder=3)
    for ch in problem.channels:
        p = _mm(ch.points)[:, [i, j]]
        nrm = _perp2(np.asarray(ch.tangents, dtype=float)[:, [i, j]])
        r = _mm(np.broadcast_to(np.asarray(ch.radius, dtype=float), (len(p),)))[:, None]
        for sgn in (1, -1):
            w = p + sgn * nrm * r
            ax.plot(w[:, 0], w[:, 1], color="#5b8fd0", lw=0.8, ls=(0, (3, 2)), zorder=3)
    for cp in problem.checkpoints:
        c = _mm(cp.position)[[i, j]]
        ax.plot(*c, marker="o", mfc="none", mec=CHECKPOINT_COLOUR, ms=8, zorder=4)
        ax.text(c[0], c[1], f"  {cp.name}", color="#7fb2ff", fontsize=8, zorder=4)
    title = ax.set_title("", fontsize=9)
    fig.supxlabel(f"grey: body, white: swept outside the body, dashed: channel walls "
                  f"({source})", fontsize=7)

    def raster(poly):
        inside = np.zeros(swept.shape, dtype=bool)
        (x0, y0), (x1, y1) = poly.min(axis=0), poly.max(axis=0)
        cols = np.nonzero((gx >= x0) & (gx <= x1))[0]
        rows = np.nonzero((gy >= y0) & (gy <= y1))[0]
        if len(cols) and len(rows):
            sub = np.stack(np.meshgrid(gx[cols], gy[rows]), axis=-1).reshape(-1, 2)
            hit = MplPath(poly).contains_points(sub).reshape(len(rows), len(cols))
            inside[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = hit
        return inside

    shown = set(np.linspace(0, len(bodies) - 1, min(max_frames, len(bodies)))
                .round().astype(int).tolist())
    writer = PillowWriter(fps=fps)
    lam = 0.0
    laid_out = False
    with atomic_path(path, suffix=".gif") as tmp, writer.saving(fig, tmp, dpi):
        for k, (centre, label) in enumerate(bodies):
            poly = _ribbon(centre, hw)
            inside = raster(poly)
            swept |= inside
            white = swept & ~inside
            lam = float(white.sum() / max(int(inside.sum()), 1))
            if k not in shown:
                continue
            img.set_data(white.astype(float))
            body_patch.set_xy(poly)
            title.set_text(f"{label}   λ_FTL = {lam:.2f}")
            if not laid_out:      # lay out once, then freeze the layout (speed)
                fig.canvas.draw()
                fig.set_layout_engine("none")
                laid_out = True
            writer.grab_frame()
    return FigureManifest(kind="animation", axes={"animation": "FTL cycles with swept area"},
                          checkpoints=tuple(str(c.name) for c in problem.checkpoints),
                          views=(views[0][0],), frames=len(shown),
                          notes=(f"final λ_FTL {lam:.3f}", source))


# --------------------------------------------------------------------------- report
def force_table_rows(tables: Mapping[str, Mapping], checkpoint_names: Sequence[str]
                     ) -> list[list[str]]:
    """Rows of a paper-style table (Table II): checkpoint, then per phase one cell per column.

    tables: column label -> forces_mN dict ({checkpoint: {phase1..3: mN | None}}); the
    labels may be modes ("fjm", "tdcr": printed as FJM-assisted / tendon-only) or any
    text ("measured (fjm)").  Header row first.  Cells as in the paper: "–" no segment
    passed, "NT" no touch, else the value in mN ("mean±sd" for {"mean", "sd"} cells).
    """
    cols = list(tables)
    header = ["checkpoint"] + [f"{PHASE_LABELS[ph]}: {MODE_LABELS.get(c, c)}"
                               for ph in PHASES for c in cols]
    rows = [header]
    for cp in checkpoint_names:
        row = [cp]
        for ph in PHASES:
            for c in cols:
                v = ((tables[c] or {}).get(cp) or {}).get(ph)
                if isinstance(v, Mapping):
                    mean, sd = v.get("mean"), v.get("sd")
                    row.append(_fmt_force(mean) + (f"±{float(sd):.0f}" if sd and mean else ""))
                else:
                    row.append(_fmt_force(v))
        rows.append(row)
    return rows


def _column_colour(label: str) -> str:
    low = label.lower()
    return TDCR_COLOUR if ("tdcr" in low or "tendon" in low) else FJM_COLOUR


def build_report(traces: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                 tables: Mapping[str, Mapping] | None = None,
                 phases: Sequence[tuple[str, float, float]] = (),
                 events: Sequence[tuple[float, str]] = (),
                 motion: tuple[np.ndarray, np.ndarray] | None = None,
                 title: str = "Execution report",
                 time_label: str = "time (s)", note: str | None = None
                 ) -> tuple[Figure, FigureManifest]:
    """Force traces per checkpoint over time (paper Fig. 5) and the Table II style table.

    traces: checkpoint name -> (t (K,) s, force (K,) mN) readings; a checkpoint with
        no readings gets an empty panel that says so.
    tables: column label -> forces_mN dict ({checkpoint: {phase1..3: mN|None}}), e.g.
        {"predicted (fjm)": ..., "measured (fjm)": ...}; see :func:`force_table_rows`.
    phases: (label, t_start, t_end) spans shaded on every panel (phase I/II/III).
    events: (t, label) thin vertical markers (e.g. cycle starts).
    motion: (t (M,) s, base (M,) mm): the executed base advance, drawn as the top panel.
    note: a line printed where the table would be when there is none.
    Returns (Figure, FigureManifest) with the table rows in ``manifest.table``.
    """
    names = list(traces)
    panels: list[tuple[str, np.ndarray, np.ndarray]] = []
    if motion is not None and len(motion[0]):
        panels.append(("__motion__", *(np.asarray(a, dtype=float) for a in motion)))
    panels += [(nm, *(np.asarray(a, dtype=float) for a in traces[nm])) for nm in names]
    n = len(panels)
    n_rows = len(names) + 1
    fig = _new_figure(12.0, 2.2 * n + 0.32 * n_rows + 1.6)
    gs = fig.add_gridspec(n + 1, 1, height_ratios=[1.0] * n + [0.16 * n_rows + 0.25])
    axes_titles = {}
    share = None
    phase_colours = ["#e8f0fe", "#fdf2e0", "#e9f7ec"]
    handles, legend_labels = [], []
    for k, (name, t, f) in enumerate(panels):
        ax = fig.add_subplot(gs[k, 0], sharex=share)
        share = share or ax
        for q, (lab, t0, t1) in enumerate(phases):
            ax.axvspan(t0, t1, color=phase_colours[q % 3], zorder=0, label=f"phase {lab}")
        for te, _lab in events:
            ax.axvline(te, color="#bbbbbb", lw=0.5, zorder=1)
        if name == "__motion__":
            ax.plot(t, f, color="#444444", lw=1.4, zorder=3, label="base position")
            ax.set_ylabel("base (mm)")
            ttl = "executed base advance (the tip's route position)"
            axes_titles["motion"] = ttl
        else:
            ax.plot(t, f, color=CHECKPOINT_COLOUR, lw=1.2, zorder=3, label="measured force")
            if not len(f):
                ax.text(0.5, 0.5, "no readings from this checkpoint", transform=ax.transAxes,
                        ha="center", va="center", color="#888888")
            top = 1.0
            if len(f) and np.nanmax(f) > 0.05:
                km = int(np.nanargmax(f))
                ax.plot(t[km], f[km], "v", color="#d62728", zorder=4, label="peak")
                ax.annotate(f"peak {f[km]:.1f} mN", (t[km], f[km]), xytext=(5, -2),
                            textcoords="offset points", fontsize=8, color="#d62728",
                            va="top")
                top = max(top, float(np.nanmax(f)))
            ax.set_ylim(min(0.0, float(np.nanmin(f)) if len(f) else 0.0), top * 1.25)
            ax.ticklabel_format(axis="y", useOffset=False, style="plain")
            ax.set_ylabel(f"{name}\nforce (mN)")
            ttl = f"checkpoint '{name}'"
            axes_titles[f"trace:{name}"] = ttl
        ax.grid(True, alpha=0.3)
        ax.set_title(ttl, fontsize=10, loc="left")
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in legend_labels:
                handles.append(h)
                legend_labels.append(lab)
        if k < n - 1:
            ax.tick_params(labelbottom=False)
        else:
            ax.set_xlabel(time_label)
    if events:
        from matplotlib.lines import Line2D
        handles.append(Line2D([], [], color="#bbbbbb", lw=0.8))
        legend_labels.append("cycle start")
    if handles:
        fig.legend(handles, legend_labels, fontsize=8, loc="outside lower center",
                   ncol=len(handles))
    ax_t = fig.add_subplot(gs[n, 0])
    ax_t.axis("off")
    rows = force_table_rows(tables or {}, names) if tables and names else []
    if rows and len(rows[0]) > 1:
        tab = ax_t.table(cellText=rows[1:], colLabels=rows[0], loc="center", cellLoc="center")
        tab.auto_set_font_size(False)
        tab.set_fontsize(9)
        tab.scale(1.0, 1.3)
        for (r, c), cell in tab.get_celld().items():
            if r == 0:
                cell.set_text_props(fontweight="bold")
            elif c > 0:
                cell.get_text().set_color(_column_colour(rows[0][c]))
    else:
        ax_t.text(0.5, 0.5, note or "no force table (the journal has no checkpoint readings)",
                  ha="center", va="center", transform=ax_t.transAxes)
    ttl = "highest mean force per segment (mN), per checkpoint and phase (paper Table II)"
    ax_t.set_title(ttl, fontsize=10)
    axes_titles["table"] = ttl
    fig.suptitle(title, fontsize=13, fontweight="bold")
    axes_titles["figure"] = title
    manifest = FigureManifest(kind="report", axes=axes_titles, checkpoints=tuple(names),
                              legends={"traces": tuple(legend_labels)},
                              modes=tuple(tables or {}), table=tuple(tuple(r) for r in rows))
    return fig, manifest


def save_report(traces, path: str | os.PathLike, *, dpi: int = 110, **kwargs) -> FigureManifest:
    """Build the report (see :func:`build_report`) and write it atomically to ``path``."""
    fig, manifest = build_report(traces, **kwargs)
    atomic_savefig(fig, path, dpi=dpi, bbox_inches="tight", pad_inches=0.15)
    return manifest



# --------------------------------------------------------------------------- benchmarks
def build_cost_curve(points: Sequence[Mapping], *, title: str = "cost against path length"
                     ) -> tuple[Figure, FigureManifest]:
    """Plot benchmark cost against path length, one line per series.

    points: dicts with ``series`` (str), ``length_mm`` (path length, mm; or ``n_slots``),
    ``cost`` (median), optional ``lo`` / ``hi`` (spread, drawn as error bars) and
    ``cost_unit`` (default "s").  Series with several cost units get one panel per unit.
    The y axis is logarithmic when a panel's costs span more than 30x, the x axis when
    the lengths span more than 10x (log-log: the slope is the scaling exponent).
    """
    pts = [dict(p) for p in points if isinstance(p.get("cost"), (int, float))]
    units_ = []
    for p in pts:
        u = str(p.get("cost_unit", "s"))
        p["cost_unit"] = u
        if u not in units_:
            units_.append(u)
    fig = _new_figure(7.5, 3.6 * max(len(units_), 1) + 0.6)
    axes_titles, legends = {}, {}
    if not pts:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no benchmark provided cost-against-length points",
                ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    for k, u in enumerate(units_):
        ax = fig.add_subplot(len(units_), 1, k + 1)
        mine = [p for p in pts if p["cost_unit"] == u]
        xkey = "length_mm" if all("length_mm" in p for p in mine) else "n_slots"
        series = list(dict.fromkeys(p["series"] for p in mine))
        for sname in series:
            rows = sorted((p for p in mine if p["series"] == sname), key=lambda p: p[xkey])
            x = np.array([float(p[xkey]) for p in rows])
            y = np.array([float(p["cost"]) for p in rows])
            lo = np.array([float(p.get("lo", p["cost"])) for p in rows])
            hi = np.array([float(p.get("hi", p["cost"])) for p in rows])
            ax.errorbar(x, y, yerr=np.vstack([np.maximum(y - lo, 0), np.maximum(hi - y, 0)]),
                        marker="o", ms=4, capsize=3, lw=1.4, label=sname)
        ys = [float(p["cost"]) for p in mine if float(p["cost"]) > 0]
        if ys and max(ys) / min(ys) > 30:
            ax.set_yscale("log")
        xs = [float(p[xkey]) for p in mine if float(p[xkey]) > 0]
        if xs and max(xs) / min(xs) > 10:  # log-log: the slope is the scaling exponent
            ax.set_xscale("log")
        ax.set_xlabel("path length (mm)" if xkey == "length_mm" else "path slots")
        ax.set_ylabel(f"cost ({u})")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ttl = f"{title} ({u})" if len(units_) > 1 else title
        ax.set_title(ttl, fontsize=11)
        axes_titles[f"cost:{u}"] = ttl
        legends[f"cost:{u}"] = tuple(series)
    return fig, FigureManifest(kind="cost_curve", axes=axes_titles, legends=legends)


def save_cost_curve(points: Sequence[Mapping], path: str | os.PathLike, *, dpi: int = 110,
                    **kwargs) -> FigureManifest:
    """Build the cost curve (see :func:`build_cost_curve`) and write it atomically."""
    fig, manifest = build_cost_curve(points, **kwargs)
    atomic_savefig(fig, path, dpi=dpi)
    return manifest
