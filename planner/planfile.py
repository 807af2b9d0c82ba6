"""Plan files: the JSON a ``jsnake plan`` run writes and later stages read.

The shape is DESIGN.md's "plan file" (file units: mm, deg, mN, s)::

    {
      "format": "jsnake-plan/1",
      "robot": {...RobotSpec.to_mm_dict()...},
      "problem": {"name": ..., "file": ..., "sha256": ..., "dim": 2|3, "bend_mode": ...},
      "path": {"joints": [{"bend_deg": ..., "twist_deg": ...}, ...],   # per joint, entry first
               "signed_bends_deg": [...] (2D only),
               "points_mm": [[x, y, z], ...],                          # entry first, tip last
               "min_clearance_mm": ..., "clearances_mm": [...], "length_mm": ...,
               "tip_error_mm": ...},
      "solver": {"search": {"planner": ..., "seed": ..., "time_s": ..., "status": ...}, ...},
      ... later stages add "cycles", "predicted", "schedule", "solver.optimize", ...
    }

:func:`write_plan` writes atomically (temporary file in the same directory, then
``os.replace``); :func:`read_plan` validates the parts every reader relies on and raises
:class:`~planner.errors.PlanFileError` naming the file and the field.  Stages that add
sections (optimise, schedule, preview) validate their own sections; unknown top-level
keys are kept, so a file from a later stage still reads here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .errors import PlanFileError
from .fileio import atomic_write_text, json_safe

FORMAT = "jsnake-plan/1"

__all__ = ["FORMAT", "write_plan", "read_plan", "validate_plan", "plan_from_search",
           "plan_add_optimized", "plan_add_schedule", "validate_stage_sections"]


def _json_default(o):
    try:
        import numpy as np

        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def write_plan(path, plan: dict) -> Path:
    """Validate ``plan`` and write it as JSON to ``path`` atomically; returns the Path.

    Raises :class:`PlanFileError` if the dict is not a valid plan (nothing is written).
    """
    path = Path(path)
    validate_plan(plan, name=str(path))
    text = json.dumps(plan, indent=2, default=_json_default, allow_nan=False) + "\n"
    atomic_write_text(path, text)
    return path


def read_plan(path) -> dict:
    """Read and validate a plan file; returns the dict (file units).

    Raises :class:`PlanFileError` naming the file and the field for a missing file,
    broken JSON, a wrong ``format`` or a malformed ``robot``/``problem``/``path``/``solver``.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanFileError(f"{path}: no such plan file. Write one with `jsnake plan "
                            "PROBLEM.toml -o PLAN.json`.", file=str(path)) from None
    except OSError as exc:
        raise PlanFileError(f"{path}: cannot read the plan file ({exc.strerror}).",
                            file=str(path)) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanFileError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: "
                            f"{exc.msg}).", file=str(path)) from None
    validate_plan(data, name=str(path))
    return data


def _fail(name, field, msg):
    raise PlanFileError(f"{name}: field '{field}' {msg}", file=name, field=field)


def _num(name, field, v, *, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(name, field, f"is {v!r}, expected a finite number.")
    if nonneg and v < 0:
        _fail(name, field, f"is {v!r}, expected a number >= 0.")
    return float(v)


def validate_plan(plan, *, name: str = "plan") -> None:
    """Check the sections this module owns (format, robot, problem, path, solver.search).

    Raises :class:`PlanFileError` naming ``name`` and the field path.
    """
    if not isinstance(plan, dict):
        raise PlanFileError(f"{name}: a plan must be a JSON object, not "
                            f"{type(plan).__name__}.", file=name)
    fmt = plan.get("format")
    if fmt != FORMAT:
        if isinstance(fmt, str) and fmt.startswith("jsnake-plan/"):
            _fail(name, "format", f"is {fmt!r}; this version reads {FORMAT!r}. Re-run "
                  "`jsnake plan` to regenerate the plan.")
        _fail(name, "format", f"is {fmt!r}, expected {FORMAT!r} (is this a plan file?).")
    robot = plan.get("robot")
    if not isinstance(robot, dict):
        _fail(name, "robot", "is missing or not an object (expected the robot parameters in mm).")
    from .errors import ProblemFileError
    from .robot import RobotSpec

    try:
        spec = RobotSpec.from_mm_dict(robot, file=name, prefix="robot")
    except ProblemFileError as exc:
        raise PlanFileError(exc.message, file=name, field=exc.field) from None
    prob = plan.get("problem")
    if not isinstance(prob, dict):
        _fail(name, "problem", "is missing or not an object (expected name and sha256).")
    if not isinstance(prob.get("name"), str):
        _fail(name, "problem.name", f"is {prob.get('name')!r}, expected a string.")
    sha = prob.get("sha256")
    if not (isinstance(sha, str) and len(sha) == 64
            and all(c in "0123456789abcdef" for c in sha)):
        _fail(name, "problem.sha256", f"is {sha!r}, expected 64 lowercase hex digits.")
    path = plan.get("path")
    if not isinstance(path, dict):
        _fail(name, "path", "is missing or not an object.")
    joints = path.get("joints")
    if not isinstance(joints, list) or not joints:
        _fail(name, "path.joints", "is missing or empty (expected a list of "
              "{bend_deg, twist_deg}).")
    if len(joints) > spec.segment_count:
        _fail(name, "path.joints", f"has {len(joints)} joints, more than the robot's "
              f"{spec.segment_count} segments.")
    lim = math.degrees(spec.bend_limit_max)
    for i, j in enumerate(joints):
        f = f"path.joints[{i}]"
        if not isinstance(j, dict):
            _fail(name, f, "is not an object with bend_deg and twist_deg.")
        for key in ("bend_deg", "twist_deg"):
            if key not in j:
                _fail(name, f"{f}.{key}", "is missing.")
        b = _num(name, f"{f}.bend_deg", j["bend_deg"], nonneg=True)
        if b > lim + 1e-6:
            _fail(name, f"{f}.bend_deg", f"is {b:g}, above the robot's {lim:g} deg maximum.")
        t = _num(name, f"{f}.twist_deg", j["twist_deg"])
        if not 0.0 <= t < 360.0:
            _fail(name, f"{f}.twist_deg", f"is {t:g}, expected an angle in [0, 360).")
    pts = path.get("points_mm")
    if not isinstance(pts, list) or len(pts) != len(joints) + 1:
        _fail(name, "path.points_mm", f"must list {len(joints) + 1} points (entry first, tip "
              f"last), found {len(pts) if isinstance(pts, list) else pts!r}.")
    for i, p in enumerate(pts):
        if not (isinstance(p, list) and len(p) == 3):
            _fail(name, f"path.points_mm[{i}]", f"is {p!r}, expected [x, y, z] in mm.")
        for k, v in enumerate(p):
            _num(name, f"path.points_mm[{i}][{k}]", v)
    for key in ("min_clearance_mm", "length_mm"):
        if key not in path:
            _fail(name, f"path.{key}", "is missing.")
        _num(name, f"path.{key}", path[key], nonneg=(key == "length_mm"))
    solver = plan.get("solver")
    if not isinstance(solver, dict) or not isinstance(solver.get("search"), dict):
        _fail(name, "solver.search", "is missing (expected planner, seed, time_s, status).")
    s = solver["search"]
    for key in ("planner", "status"):
        if not isinstance(s.get(key), str):
            _fail(name, f"solver.search.{key}", f"is {s.get(key)!r}, expected a string.")
    if isinstance(s.get("seed"), bool) or not isinstance(s.get("seed"), int):
        _fail(name, "solver.search.seed", f"is {s.get('seed')!r}, expected an integer.")
    _num(name, "solver.search.time_s", s.get("time_s"), nonneg=True)
    validate_stage_sections(plan, name=name)


def plan_from_search(problem, result) -> dict:
    """Build the plan dict (file units) from a Problem and an exact SearchResult."""
    from . import units

    if result.status != "exact":
        raise ValueError("only an exact search result makes a plan")
    joints = [{"bend_deg": round(float(units.rad_to_deg(b)), 9),
               "twist_deg": round(float(units.rad_to_deg(g)) % 360.0, 9) % 360.0}
              for b, g in zip(result.bends, result.directions, strict=True)]
    path = {
        "joints": joints,
        "points_mm": [[round(float(v), 6) for v in units.m_to_mm(p)] for p in result.points],
        "min_clearance_mm": round(float(units.m_to_mm(result.min_clearance)), 6),
        "clearances_mm": [round(float(v), 6) for v in units.m_to_mm(result.clearances)],
        "length_mm": round(float(units.m_to_mm(result.length)), 6),
        "tip_error_mm": round(float(units.m_to_mm(result.tip_error)), 6),
    }
    if result.signed_bends is not None:
        path["signed_bends_deg"] = [round(float(units.rad_to_deg(b)), 9)
                                    for b in result.signed_bends]
    d = result.diagnostics
    search = {
        "planner": result.planner,
        "seed": int(result.seed),
        "time_s": round(float(result.time_s), 6),
        "status": result.status,
        "formulation": "ompl.control, one step = one segment, pure-pursuit guided; "
                       "LM refinement; exact check",
        "propagations": int(d.get("propagations", 0)),
        "candidates": int(d.get("candidates", 0)),
        "restarts": int(d.get("restarts", 0)),
    }
    if "approach_error_deg" in d:
        search["approach_error_deg"] = round(float(d["approach_error_deg"]), 4)
    return {
        "format": FORMAT,
        "robot": problem.robot.to_mm_dict(),
        "problem": {"name": problem.name, "file": problem.file, "sha256": problem.sha256,
                    "dim": int(problem.dim), "bend_mode": problem.bend_mode,
                    "margin_mm": float(units.m_to_mm(problem.margin)),
                    "goal_tolerance_mm": float(units.m_to_mm(problem.goal.tolerance))},
        "path": path,
        "solver": {"search": search},
    }


# ----------------------------------------------------------------------------- optimise +
# schedule sections (engineer O): "cycles", "predicted", "schedule", "execution",
# "solver.optimize"; the optimised bends replace "path" (the search's path is kept
# under "search_path").
def plan_add_optimized(plan: dict, problem, result, *, schedule=None, duration_s=None,
                       tendon_only=None, fjm=None) -> dict:
    """Add an :class:`~planner.optimize.OptimizeResult` (and its compiled ``schedule``, a
    list of :mod:`hw.commands`) to ``plan`` in file units; returns ``plan``.

    ``path`` becomes the optimised chain (the search's path moves to ``search_path``),
    ``cycles`` lists per cycle ``segments`` (= joints advanced), ``bend_deg``,
    ``direction_deg`` and ``fjm_order``; ``predicted`` is the mechanics model's
    prediction (DESIGN.md force shape, ``mode``, ``strategy``, ``metrics``) of the plan's
    mode, with the other mode's prediction of the same path and cycles: the tendon-only
    one under ``predicted.tendon_only`` (``tendon_only``, for an FJM plan) or the
    FJM-assisted one under ``predicted.fjm`` (``fjm``, for a tendon-only plan), and
    ``predicted.compare`` = {"fjm_peak_mN", "tendon_only_peak_mN", "fjm_mean_mN",
    "tendon_only_mean_mN"} when both exist; ``schedule`` the command list (mm, deg, s);
    ``execution`` its duration.  ``result.status`` "optimal" (path source "optimize") or
    "search_path" (the verified search path; path source "search", and
    ``solver.optimize.status`` says so with the failure that caused it)."""
    import numpy as np

    from . import geometry, units

    spec = problem.robot
    th, g = np.asarray(result.bends, float), np.asarray(result.directions, float)
    pts = np.asarray(result.points, float)
    search_path = plan.get("path")
    fk_poles = None
    try:
        from .optimize import chain_fk
        nlp_bends = (result.signed_bends if problem.dim == 2 else result.bend_vectors)
        fk_poles = chain_fk(problem, nlp_bends).poles
        clr = geometry.segment_clearance(problem, fk_poles[:, 0], fk_poles[:, 1], spec.radius)
    except Exception:  # noqa: BLE001 - clearance is informative here; the optimiser checked it
        clr = np.full(th.size, float(result.diagnostics.get("min_clearance_m", float("nan"))))
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    path = {
        "joints": [{"bend_deg": round(float(units.rad_to_deg(b)), 9),
                    "twist_deg": round(float(units.rad_to_deg(d)) % 360.0, 9) % 360.0}
                   for b, d in zip(th, g, strict=True)],
        "points_mm": [[round(float(v), 6) for v in units.m_to_mm(p)] for p in pts],
        "min_clearance_mm": round(float(units.m_to_mm(float(np.min(clr)))), 6),
        "clearances_mm": [round(float(v), 6) for v in units.m_to_mm(np.asarray(clr))],
        "length_mm": round(float(units.m_to_mm(length)), 6),
        "tip_error_mm": round(float(units.m_to_mm(result.diagnostics["tip_error_m"])), 6),
        "source": "search" if result.status == "search_path" else "optimize",
    }
    if result.signed_bends is not None:
        path["signed_bends_deg"] = [round(float(units.rad_to_deg(b)), 9)
                                    for b in result.signed_bends]
    if search_path is not None:
        plan["search_path"] = search_path
    plan["path"] = path
    plan["mode"] = result.mode
    plan["strategy"] = result.strategy
    plan["cycles"] = [{**c.to_json(), "joints_advanced": int(c.segments)} for c in result.cycles]
    pred = {}
    if result.predicted is not None:
        pred = dict(result.predicted.to_json())
    else:
        pred = {"status": "unavailable", "mode": result.mode, "strategy": result.strategy,
                "forces_mN": None, "metrics": {},
                "note": "the mechanics model cannot simulate this problem (it is planar)"}
    pred["objective"] = json_safe({k: float(v) for k, v in result.objective.items()})
    pred["force_model"] = result.solver.get("force_model")
    if tendon_only is not None:
        pred["tendon_only"] = dict(tendon_only.to_json())
    if fjm is not None:
        pred["fjm"] = dict(fjm.to_json())
    both = {"fjm": result.predicted if result.mode == "fjm" else fjm,
            "tendon_only": result.predicted if result.mode == "tdcr" else tendon_only}
    if all(v is not None for v in both.values()):
        pred["compare"] = json_safe({
            f"{k}_{m}_mN": 1e3 * float(v.metrics[f"{m}_wall_force_n"])
            for k, v in both.items() for m in ("peak", "mean")})
    plan["predicted"] = pred
    if schedule is not None:
        plan_add_schedule(plan, schedule, duration_s)
    sol = json_safe({k: v for k, v in result.solver.items()})
    sol["partition"] = [int(k) for k in result.partition]
    sol["result"] = result.status
    sol["plan_source"] = path["source"]
    plan.setdefault("solver", {})["optimize"] = sol
    return plan


def plan_add_schedule(plan: dict, schedule, duration_s: float) -> dict:
    """Add a compiled schedule (list of :mod:`hw.commands`) and its ``execution``
    summary (duration s, commands, cycles, jam switches) to ``plan``; returns ``plan``."""
    from hw.commands import schedule_to_json

    plan["schedule"] = schedule_to_json(schedule)
    n_sw = sum(1 for c in plan["schedule"] if c["op"] in ("jam", "release"))
    plan["execution"] = {"duration_s": round(float(duration_s or 0.0), 6),
                         "commands": len(schedule), "cycles": len(plan.get("cycles") or []),
                         "jam_switches": n_sw}
    return plan


def validate_stage_sections(plan: dict, *, name: str = "plan") -> None:
    """Validate ``cycles``, ``predicted`` and ``schedule`` when present (PlanFileError)."""
    cycles = plan.get("cycles")
    path = plan.get("path") or {}
    if cycles is not None:
        if not isinstance(cycles, list) or not cycles:
            _fail(name, "cycles", "must be a non-empty list of cycles.")
        total = 0
        for i, c in enumerate(cycles):
            f = f"cycles[{i}]"
            if not isinstance(c, dict):
                _fail(name, f, "is not an object.")
            k = c.get("segments")
            if isinstance(k, bool) or not isinstance(k, int) or k < 1:
                _fail(name, f"{f}.segments", f"is {k!r}, expected an integer >= 1.")
            total += k
            b = _num(name, f"{f}.bend_deg", c.get("bend_deg"), nonneg=True)
            if b > 15.0 + 1e-6:
                _fail(name, f"{f}.bend_deg", f"is {b:g}, above the 15 deg maximum.")
            _num(name, f"{f}.direction_deg", c.get("direction_deg"))
            order = c.get("fjm_order")
            if not isinstance(order, list) or not all(
                    isinstance(x, int) and not isinstance(x, bool) for x in order) or \
                    len(set(order)) != len(order):
                _fail(name, f"{f}.fjm_order", f"is {order!r}, expected a list of distinct "
                      "FJM numbers (empty for tendon-only).")
        joints = path.get("joints")
        if isinstance(joints, list) and total != len(joints):
            _fail(name, "cycles", f"advance {total} segments in all, but the path has "
                  f"{len(joints)} joints.")
    pred = plan.get("predicted")
    if pred is not None:
        if not isinstance(pred, dict) or pred.get("mode") not in ("fjm", "tdcr"):
            _fail(name, "predicted.mode", "must be 'fjm' or 'tdcr'.")
        forces = pred.get("forces_mN")
        if forces is not None:
            if not isinstance(forces, dict):
                _fail(name, "predicted.forces_mN", "must be an object per checkpoint.")
            for cp, phases in forces.items():
                if not isinstance(phases, dict):
                    _fail(name, f"predicted.forces_mN.{cp}", "must map phase1..3 to mN.")
                for ph, v in phases.items():
                    if v is not None:
                        _num(name, f"predicted.forces_mN.{cp}.{ph}", v, nonneg=True)
    sched = plan.get("schedule")
    if sched is not None:
        from hw.commands import schedule_from_json
        from hw.errors import ScheduleError
        try:
            schedule_from_json(sched)
        except ScheduleError as exc:
            raise PlanFileError(f"{name}: {exc.message}", file=name,
                                field=getattr(exc, "field", "schedule")) from None
