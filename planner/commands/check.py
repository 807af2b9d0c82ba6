"""``jsnake check FILE [FILE...] [--json]``: validate problem files and summarise them.

For each file: the route length against the robot's length, the narrowest free width
along the route against the robot's diameter (plus twice the margin), the tightest turn
as the heading change over one segment length (about the bend per joint the robot needs
there) against the bend limit, the checkpoints and the goal.  Exit code 0 when every
file is valid, 2 when any is malformed (each error is one paragraph, no traceback).
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from .. import geometry, units
from ..errors import BadInputError, JSnakeError
from ..fileio import sniff_kind
from ..problem import Problem, load_problem

DESCRIPTION = """\
Validate one or more problem files (TOML, docs/problem-format.md) and summarise each
against its robot: route length, narrowest point (free width along the route vs. the
robot diameter plus twice the margin, with its arc length s), tightest turn (heading
change over one segment length, i.e. roughly the bend per joint needed, vs. the bend
limit of the file's bend mode), checkpoints and goal.  Exit status: 0 all files valid,
2 a file is missing or malformed (the message names the file and the field)."""


def register(sub) -> None:
    p = sub.add_parser("check", help="validate a problem file and summarise it against the robot",
                       description=DESCRIPTION)
    p.add_argument("files", nargs="+", metavar="FILE", help="problem file(s) (.toml)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON object {ok, files: [...]} instead of text (mm, deg)")
    p.set_defaults(func=run)


def summarise(problem: Problem) -> dict:
    """A JSON-ready summary of a problem in file units (mm, deg).

    Keys: name, file, sha256, dim, bend_mode, bend_limit_deg, robot {segment_count,
    length_mm, diameter_mm}, margin_mm, route_length_mm, entry_clearance_mm, narrowest
    {width_mm, s_mm, position_mm, required_mm, spare_mm, ok} (see
    :func:`free_width_profile`), tightest_turn {deg_per_joint, s_mm, limit_deg, max_deg,
    ok, verdict}, checkpoints [...], goal {...}, paper, warnings [...].
    """
    spec = problem.robot
    L = spec.segment_length
    cache = geometry.prepare(problem)
    s_narrow, width, centre_narrow = narrowest_point(problem)
    required = spec.diameter + 2.0 * problem.margin
    s, _, _ = problem.centreline(ds=0.0005)
    # heading change over a window of one segment length centred at each s
    half = 0.5 * L
    lo = np.clip(s - half, 0.0, s[-1])
    hi = np.clip(s + half, 0.0, s[-1])
    _, t_lo = problem.point_at(lo)
    _, t_hi = problem.point_at(hi)
    ang = np.arccos(np.clip((t_lo * t_hi).sum(1), -1.0, 1.0))
    # scale partial windows at the route ends to a full segment length
    span = np.maximum(hi - lo, 1e-12)
    ang = ang * np.where(span > 0.5 * L, L / span, 0.0)
    j = int(np.argmax(ang))
    turn = float(ang[j])
    limit = problem.bend_limit
    if turn <= limit + 1e-9:
        verdict = "ok"
    elif turn <= spec.bend_limit_max + 1e-9:
        verdict = (f"exceeds the {problem.bend_mode} limit but not the robot's maximum "
                   f"{units.rad_to_deg(spec.bend_limit_max):g} deg")
    else:
        verdict = "exceeds the robot's maximum bend: the robot cannot follow the centreline"
    warnings = []
    if width < required:
        warnings.append(f"the free width narrows to {units.m_to_mm(width):.2f} mm at s = "
                        f"{units.m_to_mm(s_narrow):.1f} mm, below the "
                        f"{units.m_to_mm(required):g} mm the body and margins need")
    entry_clear = float(cache.signed_distance(problem.entry.position)[0]) - spec.radius
    if entry_clear < problem.margin:
        warnings.append(f"the body at the entry has {units.m_to_mm(entry_clear):.2f} mm clearance, "
                        f"less than the {units.m_to_mm(problem.margin):g} mm margin")
    if verdict != "ok":
        warnings.append(f"the route turns {units.rad_to_deg(turn):.1f} deg per segment length at "
                        f"s = {units.m_to_mm(s[j]):.1f} mm: {verdict}")
    body = spec.length
    if problem.route_length > body * 1.06 + 0.001:
        warnings.append(f"the route ({units.m_to_mm(problem.route_length):.1f} mm) is longer than "
                        f"the robot ({spec.segment_count} x {units.m_to_mm(L):g} mm = "
                        f"{units.m_to_mm(body):g} mm): set [robot] segment_count higher")
    goal_sd = float(cache.signed_distance(problem.goal.position)[0])
    goal_clear = goal_sd - spec.radius
    if goal_clear < problem.margin:
        warnings.append(f"the tip's body capsule at the goal has "
                        f"{units.m_to_mm(goal_clear):.2f} mm clearance, less than the "
                        f"{units.m_to_mm(problem.margin):g} mm margin")
    _, g_tan = problem.point_at(problem.route_length)
    return {
        "file": problem.file,
        "name": problem.name,
        "sha256": problem.sha256,
        "dim": problem.dim,
        "bend_mode": problem.bend_mode,
        "bend_limit_deg": _r(units.rad_to_deg(limit), 3),
        "robot": {"segment_count": spec.segment_count,
                  "segment_length_mm": _r(units.m_to_mm(L), 3),
                  "length_mm": _r(units.m_to_mm(body), 3),
                  "diameter_mm": _r(units.m_to_mm(spec.diameter), 3)},
        "margin_mm": _r(units.m_to_mm(problem.margin), 3),
        "counts": {"channels": len(problem.channels), "pieces": len(problem.primitives),
                   "chambers": len(problem.chambers), "obstacles": len(problem.obstacles),
                   "checkpoints": len(problem.checkpoints)},
        "route_length_mm": _r(units.m_to_mm(problem.route_length), 3),
        "entry_clearance_mm": _r(units.m_to_mm(entry_clear), 3),
        "narrowest": {"width_mm": _r(units.m_to_mm(width), 3),
                      "s_mm": _r(units.m_to_mm(s_narrow), 1),
                      "position_mm": _v(centre_narrow),
                      "required_mm": _r(units.m_to_mm(required), 3),
                      "spare_mm": _r(units.m_to_mm(width - required), 3),
                      "ok": bool(width >= required)},
        "tightest_turn": {"deg_per_joint": _r(units.rad_to_deg(turn), 2),
                          "s_mm": _r(units.m_to_mm(s[j]), 1),
                          "limit_deg": _r(units.rad_to_deg(limit), 3),
                          "max_deg": _r(units.rad_to_deg(spec.bend_limit_max), 3),
                          "ok": verdict == "ok", "verdict": verdict},
        "checkpoints": [{"name": c.name, "s_mm": _r(units.m_to_mm(c.s), 2),
                         "position_mm": _v(c.position),
                         "inner_diameter_mm": _r(units.m_to_mm(2 * c.inner_radius), 3)}
                        for c in problem.checkpoints],
        "goal": {"position_mm": _v(problem.goal.position),
                 "tolerance_mm": _r(units.m_to_mm(problem.goal.tolerance), 3),
                 "approach": None if problem.goal.approach is None
                 else [_r(x, 5) for x in problem.goal.approach],
                 "tip_clearance_mm": _r(units.m_to_mm(goal_clear), 3),
                 "route_end_direction": [_r(x, 5) for x in g_tan[0]]},
        "paper": problem.paper,
        "warnings": warnings,
    }


def free_width_profile(problem: Problem, ds: float | None = None, s_query=None):
    """Free width along the route: the diameter of the largest ball centred in each cross-section.

    At route arc lengths ``s_query`` (or every ``ds`` m; default 1 mm in 2D, 2 mm in 3D),
    search the cross-section (the line, in 2D, or the disc, in 3D, perpendicular to the
    route tangent, out to the largest tube radius + 5 mm) for the point of largest signed
    distance: a coarse grid (0.5 mm in 2D, 2 mm in 3D) refined by a pattern search to
    ~0.01 mm.  Returns ``(s (M,), width (M,) = 2 x that distance, centre (M, 3))`` in m.
    A body of diameter D cannot pass a cross-section whose width is below D.
    """
    if s_query is None:
        ds = ds or (0.001 if problem.dim == 2 else 0.002)
        s_query = np.linspace(0.0, problem.route_length,
                              max(2, int(math.ceil(problem.route_length / ds)) + 1))
    s = np.asarray(s_query, dtype=float)
    pts, tan = problem.point_at(s)
    cache = geometry.prepare(problem)
    rmax = max([float(np.max(ch.radius)) for ch in problem.channels] + [0.0]) + 0.005
    if problem.dim == 2:
        n1 = np.stack([-tan[:, 1], tan[:, 0], np.zeros(len(s))], axis=1)
        n2 = np.zeros_like(n1)
        step = 0.0005
        g = np.arange(-rmax, rmax + 1e-12, step)
        off = np.stack([g, np.zeros_like(g)], axis=1)
    else:
        trial = np.where(np.abs(tan[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        n1 = trial - (trial * tan).sum(1, keepdims=True) * tan
        n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
        n2 = np.cross(tan, n1)
        step = 0.002
        g = np.arange(-rmax, rmax + 1e-12, step)
        gx, gy = np.meshgrid(g, g)
        keep = gx ** 2 + gy ** 2 <= rmax ** 2
        off = np.stack([gx[keep], gy[keep]], axis=1)

    def eval_at(o):      # o (M, K, 2) offsets -> sd (M, K)
        q = pts[:, None, :] + o[..., :1] * n1[:, None, :] + o[..., 1:] * n2[:, None, :]
        return cache.signed_distance(q.reshape(-1, 3)).reshape(o.shape[:2])

    sd = eval_at(np.broadcast_to(off, (len(s),) + off.shape))
    j = np.argmax(sd, axis=1)
    best = off[j].copy()
    val = sd[np.arange(len(s)), j]
    dirs = [(1.0, 0.0), (-1.0, 0.0)] + ([(0.0, 1.0), (0.0, -1.0), (0.7071, 0.7071),
                                          (-0.7071, -0.7071), (0.7071, -0.7071),
                                          (-0.7071, 0.7071)] if problem.dim == 3 else [])
    h = 0.5 * step
    while h > 5e-6:
        cand = best[:, None, :] + h * np.array(dirs)[None, :, :]
        sc = eval_at(cand)
        k = np.argmax(sc, axis=1)
        better = sc[np.arange(len(s)), k] > val
        best[better] = cand[better, k[better]]
        val = np.maximum(val, sc[np.arange(len(s)), k])
        if not better.any():
            h *= 0.5
    centre = pts + best[:, :1] * n1 + best[:, 1:] * n2
    return s, 2.0 * val, centre


def narrowest_point(problem: Problem):
    """(s m, width m, centre (3,) m) of the narrowest cross-section, excluding the last body
    radius before the goal (the tip's own end): the coarse :func:`free_width_profile`, then
    0.1 mm steps within one coarse step of its minimum."""
    s, w, c = free_width_profile(problem)
    usable = s <= problem.route_length - problem.robot.radius
    if not usable.any():
        usable[:] = True
    k = int(np.argmin(np.where(usable, w, np.inf)))
    step = float(s[1] - s[0]) if len(s) > 1 else 0.0
    lo, hi = max(0.0, s[k] - step), min(problem.route_length, s[k] + step)
    fine = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / 1e-4)) + 1))
    s2, w2, c2 = free_width_profile(problem, s_query=fine)
    j = int(np.argmin(w2))
    if w2[j] < w[k]:
        return float(s2[j]), float(w2[j]), c2[j]
    return float(s[k]), float(w[k]), c[k]


def _r(x, nd):
    return round(float(x), nd)


def _v(p):
    return [_r(x, 3) for x in units.m_to_mm(np.asarray(p, dtype=float))]


def format_text(summ: dict) -> str:
    """Human-readable summary (a few lines) of :func:`summarise`'s dict."""
    rb, nw, tt, g = summ["robot"], summ["narrowest"], summ["tightest_turn"], summ["goal"]
    cnt = summ["counts"]
    lines = [
        f"{summ['file']}: OK  {summ['name']} ({summ['dim']}D, {summ['bend_mode']}: "
        f"{summ['bend_limit_deg']:g} deg per joint)"
        + (f"  [paper: {summ['paper']['scenario']}]" if summ.get("paper") else ""),
        f"  robot        {rb['segment_count']} segments x {rb['segment_length_mm']:g} mm "
        f"({rb['length_mm']:g} mm), diameter {rb['diameter_mm']:g} mm, margin "
        f"{summ['margin_mm']:g} mm",
        f"  route        {summ['route_length_mm']:.2f} mm from the entry to the goal "
        f"({cnt['channels']} channel(s), {cnt['pieces']} pieces, {cnt['chambers']} chamber(s), "
        f"{cnt['obstacles']} obstacle(s))",
        f"  narrowest    {nw['width_mm']:.2f} mm free width at s = {nw['s_mm']:.1f} mm (needs "
        f"{nw['required_mm']:g} mm = body + 2 x margin: "
        + (f"{nw['spare_mm']:.2f} mm spare)" if nw["ok"] else "TOO NARROW)"),
        f"  tightest     {tt['deg_per_joint']:.2f} deg per joint at s = {tt['s_mm']:.1f} mm "
        f"(limit {tt['limit_deg']:g} deg): {tt['verdict']}",
    ]
    if summ["checkpoints"]:
        cps = ", ".join(f"{c['name']} s = {c['s_mm']:.2f} mm ({c['inner_diameter_mm']:g} mm)"
                        for c in summ["checkpoints"])
        lines.append(f"  checkpoints  {cps}")
    else:
        lines.append("  checkpoints  none")
    p = g["position_mm"]
    lines.append(f"  goal         ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm within "
                 f"{g['tolerance_mm']:g} mm; tip capsule clearance {g['tip_clearance_mm']:.2f} mm"
                 + ("" if g["approach"] is None else
                    f"; approach ({', '.join(f'{x:.3f}' for x in g['approach'])})"))
    for w in summ["warnings"]:
        lines.append(f"  warning:     {w}")
    return "\n".join(lines)


def _plan_problem(path) -> str:
    """The problem file a plan names (field ``problem.file``), or a placeholder."""
    try:
        with open(path, encoding="utf-8") as fh:
            name = (json.load(fh).get("problem") or {}).get("file")
    except (OSError, ValueError, AttributeError):
        name = None
    return str(name) if name else "PROBLEM.toml"


def run(args) -> int:
    results = []
    status = 0
    for f in args.files:
        try:
            if sniff_kind(f) == "plan":
                raise BadInputError(f"'{f}' is a plan file, not a problem: 'jsnake check' "
                                    "validates problem files (.toml); check the plan's "
                                    f"problem instead: 'jsnake check {_plan_problem(f)}'.")
            problem = load_problem(f)
            summ = summarise(problem)
            results.append({"file": f, "ok": True, "summary": summ})
            if not args.json:
                print(format_text(summ))
        except BadInputError as exc:
            status = 2
            results.append({"file": f, "ok": False, "error": exc.message})
            if not args.json:
                print(f"jsnake check: error: {exc.message}", file=sys.stderr)
        except JSnakeError as exc:
            status = max(status, 1)
            results.append({"file": f, "ok": False, "error": exc.message})
            if not args.json:
                print(f"jsnake check: error: {exc.message}", file=sys.stderr)
    if args.json:
        print(json.dumps({"ok": status == 0, "files": results}, indent=2,
                         default=lambda o: None if isinstance(o, float) and math.isnan(o) else o))
    return status
