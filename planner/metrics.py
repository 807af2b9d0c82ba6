"""Metrics of an FTL execution and the paper-style force table.

* :func:`force_table` aggregates per-state ring forces exactly as Table II does
  (Sec. V-B): per checkpoint and phase, the highest over segments of the mean
  force (time-weighted over the states in which that segment is passing the
  ring in that phase); ``None`` where no segment passed in that phase, ``0`` for
  a mean below the no-touch threshold.
* :func:`lambda_ftl` is the paper's posture error (Sec. V-A, eq. 3): swept area
  over the current body area, rasterised.
* :func:`shape_deviation_pct`, :func:`tip_error` compare the final body with the
  planned one.
* :func:`render_table` prints a force table (mN) in the paper's layout.

All inputs SI (m, N, s); mN only in :func:`render_table` and :func:`table_to_mn`.
"""

from __future__ import annotations

import math

import numpy as np

from . import units

PHASES = ("phase1", "phase2", "phase3")


def force_table(ring_names, records, nt_threshold: float = 1e-3, n_phases: int = 3) -> dict:
    """Table II aggregation.

    Parameters
    ----------
    ring_names : sequence of checkpoint names (rings in route order).
    records : iterable of states with ``phase`` (1..n_phases), ``duration`` s,
        ``ring_force`` (n_rings, n_segments) N and ``passing`` (n_rings, n_segments) bool.
    nt_threshold : N; a segment mean below it counts as no touch.

    Returns
    -------
    {name: {"phase1": N | 0.0 | None, ...}}.
    """
    names = list(ring_names)
    recs = list(records)
    try:
        rf = np.array([r.ring_force for r in recs], float)
        ps = np.array([r.passing for r in recs], bool)
    except ValueError:      # ragged (records of different robots): the plain loop
        rf = ps = None
    if rf is None or rf.ndim != 3 or ps.shape != rf.shape or rf.shape[1] < len(names):
        return _force_table_loop(names, recs, nt_threshold, n_phases)
    # all states at once (speed, issue 4): per ring and phase the same time-weighted
    # sums as the loop, over the same states in the same order
    phase = np.array([r.phase for r in recs])
    w = np.array([max(float(r.duration), 1e-6) for r in recs])
    anyp = ps.any(2)                                    # (n_states, n_rings)
    out = {}
    for k, name in enumerate(names):
        row = {}
        for ph in range(1, n_phases + 1):
            sel = np.nonzero((phase == ph) & anyp[:, k])[0]
            if not len(sel):
                row[f"phase{ph}"] = None
                continue
            mask, ws = ps[sel, k], w[sel, None]
            num = np.zeros(rf.shape[2])
            den = np.zeros(rf.shape[2])
            for a, b in zip(np.where(mask, ws * rf[sel, k], 0.0), np.where(mask, ws, 0.0),
                            strict=True):
                num += a
                den += b
            means = np.where(den > 0, num / np.maximum(den, 1e-300), 0.0)
            best = float(means.max())
            row[f"phase{ph}"] = best if best >= nt_threshold else 0.0
        out[name] = row
    return out


def _force_table_loop(names, recs, nt_threshold, n_phases) -> dict:
    """:func:`force_table` one state at a time (records of any shapes)."""
    out = {}
    for k, name in enumerate(names):
        row = {}
        for ph in range(1, n_phases + 1):
            num, den = None, None
            for r in recs:
                if r.phase != ph:
                    continue
                mask = r.passing[k]
                if not mask.any():
                    continue
                w = max(float(r.duration), 1e-6)
                if num is None:
                    num = np.zeros_like(r.ring_force[k])
                    den = np.zeros_like(r.ring_force[k])
                num += np.where(mask, w * r.ring_force[k], 0.0)
                den += np.where(mask, w, 0.0)
            if num is None:
                row[f"phase{ph}"] = None
                continue
            means = np.where(den > 0, num / np.maximum(den, 1e-300), 0.0)
            best = float(means.max())
            row[f"phase{ph}"] = best if best >= nt_threshold else 0.0
        out[name] = row
    return out


def table_to_mn(table: dict) -> dict:
    """The same table in mN (rounded to 0.1 mN), None kept: the DESIGN.md ``forces_mN``."""
    return {name: {ph: (None if v is None else round(float(units.n_to_mn(v)), 1))
                   for ph, v in row.items()} for name, row in table.items()}


def render_table(tables: dict, title: str = "Exerted force (mN)") -> str:
    """Text table in the paper's layout.

    ``tables``: {column label (e.g. "Tendon", "ES1"): forces table in N}.  Rows are the
    checkpoints, column groups the phases; NT = no touch, -- = no segment passed.
    """
    labels = list(tables)
    first = next(iter(tables.values())) if tables else {}
    rows = list(first)
    phases = sorted({ph for t in tables.values() for row in t.values() for ph in row})
    w = 7
    head1 = f"{title:<18}" + "".join(
        f"| {('Phase ' + ph[-1]):^{w * len(labels) - 1}}" for ph in phases)
    head2 = f"{'':<18}" + "".join("|" + "".join(f"{lab:>{w}}" for lab in labels)
                                 for _ in phases)
    lines = [head1, head2, "-" * len(head2)]
    for name in rows:
        cells = []
        for ph in phases:
            grp = ""
            for lab in labels:
                v = tables[lab].get(name, {}).get(ph)
                if v is None:
                    s = "--"
                elif v == 0:
                    s = "NT"
                else:
                    s = f"{units.n_to_mn(v):.0f}"
                grp += f"{s:>{w}}"
            cells.append("|" + grp)
        lines.append(f"{name:<18}" + "".join(cells))
    return "\n".join(lines)


def rasterise(rects: np.ndarray, origin, shape, res: float, width: float) -> np.ndarray:
    """Boolean occupancy grid of the body: ``rects`` (k, 4) rows (x, y, heading, length)
    of rectangles starting at (x, y) along ``heading`` with full ``width`` (m); grid of
    ``shape`` (ny, nx) cells of ``res`` m with lower-left corner ``origin``."""
    ny, nx = shape
    grid = np.zeros(shape, bool)
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    hw = 0.5 * width
    for x, y, h, ln in rects:
        c, s = math.cos(h), math.sin(h)
        ex = np.array([x, x + ln * c]) + np.array([[-1], [1]]) * hw
        ey = np.array([y, y + ln * s]) + np.array([[-1], [1]]) * hw
        i0 = max(int((ex.min() - origin[0]) / res) - 1, 0)
        i1 = min(int((ex.max() - origin[0]) / res) + 2, nx)
        j0 = max(int((ey.min() - origin[1]) / res) - 1, 0)
        j1 = min(int((ey.max() - origin[1]) / res) + 2, ny)
        if i0 >= i1 or j0 >= j1:
            continue
        X, Y = np.meshgrid(xs[i0:i1] - x, ys[j0:j1] - y)
        a = X * c + Y * s
        b = -X * s + Y * c
        grid[j0:j1, i0:i1] |= (a >= 0) & (a <= ln) & (np.abs(b) <= hw)
    return grid


def _rasterise_all(rects, origin, shape, res: float, width: float) -> np.ndarray:
    """:func:`rasterise` of the (k, 4) rectangles ``rects`` in one compiled call when a C
    compiler is available (planner.mechanics.chain.rasterise_kernel: the same arithmetic
    cell by cell, so the same grid; speed, issue 4), else :func:`rasterise`."""
    try:
        from .mechanics.chain import rasterise_kernel
        fn = rasterise_kernel()
    except ImportError:
        fn = None
    if fn is None:
        return rasterise(rects, origin, shape, res, width)
    ny, nx = shape
    grid = np.zeros(shape, np.uint8)
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    r = np.ascontiguousarray(rects, float).reshape(-1, 4)
    fn(len(r), r.ctypes.data, float(origin[0]), float(origin[1]), ny, nx, float(res),
       float(width), xs.ctypes.data, ys.ctypes.data, grid.ctypes.data)
    return grid.view(bool)


def lambda_ftl(rect_sequence, width: float, res: float = 2.5e-4) -> float:
    """Posture error lambda_FTL (Sec. V-A, eq. 3): area swept by the body over the
    sequence of states but not occupied now ("white"), over the current body area
    ("grey"); ``rect_sequence`` is a list of (k, 4) rectangle arrays (see :func:`rasterise`),
    the last one the current body."""
    seq = [np.asarray(r, float).reshape(-1, 4) for r in rect_sequence if len(r)]
    if not seq:
        return float("nan")
    allr = np.concatenate(seq)
    ends = np.concatenate([allr[:, :2], allr[:, :2] + allr[:, 3:4] * np.stack(
        [np.cos(allr[:, 2]), np.sin(allr[:, 2])], 1)])
    lo = ends.min(0) - width
    hi = ends.max(0) + width
    shape = (int(math.ceil((hi[1] - lo[1]) / res)), int(math.ceil((hi[0] - lo[0]) / res)))
    swept = _rasterise_all(allr, lo, shape, res, width)
    grey = _rasterise_all(seq[-1], lo, shape, res, width)
    white = swept & ~grey
    return float(white.sum() / max(grey.sum(), 1))


def shape_deviation_pct(points, planned_points, robot_length: float) -> float:
    """Largest distance (m) between corresponding body points, as % of the robot length."""
    a = np.asarray(points, float)
    b = np.asarray(planned_points, float)
    n = min(len(a), len(b))
    if n == 0:
        return float("nan")
    d = np.linalg.norm(a[:n] - b[:n], axis=1).max()
    return float(100.0 * d / robot_length)


def tip_error(tip, planned_tip) -> float:
    """Distance (m) between the final and the planned tip."""
    return float(np.linalg.norm(np.asarray(tip, float) - np.asarray(planned_tip, float)))
