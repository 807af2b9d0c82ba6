"""``jsnake simulate FILE --mode fjm|tdcr [--strategy ES1..ES4] [--json]``.

FILE is a problem file (TOML: its reference route -- the channel centre line
discretised into segments, one segment per cycle) or a plan file (JSON with
``path`` and ``cycles``).  Prints the paper-style force table (Table II layout) and
the metrics, or with ``--json`` the DESIGN.md shape (``forces_mN``, ``mode``,
``strategy``, ``metrics``).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from .. import metrics, units
from ..errors import BadInputError, PlanFileError

DESCRIPTION = """\
Predict the wall forces of a follow-the-leader execution with the quasi-static mechanics
model (docs/mechanics.md) and print them as the paper's Table II does: per checkpoint and
phase the highest over segments of the mean force each segment exerts while passing (mN;
NT = no touch, -- = no segment passed).  FILE is a problem file (.toml: its reference
route, one segment per cycle) or a plan file (.json with "path" and "cycles").  --mode
tdcr simulates the same robot as a plain tendon-driven robot (FJMs vented).  --strategy
chooses the FJM that goes first (ES1..ES4, the rest follow clockwise; for a plan file it
overrides the plan's FJM order).  Exit status 0, 2 for bad input, 1 if the model failed."""


def register(sub) -> None:
    p = sub.add_parser("simulate", help="predict wall forces of an FTL execution "
                       "(paper-style table)", description=DESCRIPTION)
    p.add_argument("file", metavar="FILE", help="problem file (.toml) or plan file (.json)")
    p.add_argument("--mode", choices=("fjm", "tdcr"), default="fjm",
                   help="fjm: FJM-assisted FTL (default); tdcr: tendon-only")
    p.add_argument("--strategy", choices=("ES1", "ES2", "ES3", "ES4"), default=None,
                   help="extension strategy: which FJM goes first (default ES1, or the "
                        "plan's order)")
    p.add_argument("--all-strategies", action="store_true",
                   help="print one column per strategy ES1..ES4 plus tendon-only")
    p.add_argument("--params", default=None,
                   help="mechanics parameter file (default: the packaged calibrated one)")
    p.add_argument("--json", action="store_true", help="print JSON (mN, DESIGN.md shape)")
    p.add_argument("--engine", choices=("quasistatic", "mujoco"), default="quasistatic",
                   help="quasistatic: the mechanics model (default); mujoco: replay in the "
                        "MuJoCo twin (planner/twin.py, needs the 'twin' extra), same table")
    p.set_defaults(func=run)


def _load_input(path: str):
    """(problem, bends (n,), directions (n,), cycles or None, source kind)."""
    from ..fileio import check_input_file
    from ..problem import load_problem
    from ..schedule import Cycle
    from .preview import load_plan
    f = Path(path)
    if not f.exists():
        raise BadInputError(f"{path}: file not found (expected a problem .toml or a plan "
                            ".json).", file=str(path))
    if f.suffix.lower() == ".json":
        check_input_file(f, "plan file", error=PlanFileError,
                         hint="Give a plan .json written by 'jsnake plan' (or a problem "
                              ".toml); this is not a text/JSON file.")
        try:
            plan = json.loads(f.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise PlanFileError(f"{path}: not valid JSON ({exc}).", file=str(path)) from None
        if not isinstance(plan, dict) or "path" not in plan or "cycles" not in plan:
            raise PlanFileError(f"{path}: a plan file needs 'path' and 'cycles' sections "
                                "(DESIGN.md plan shape).", file=str(path))
        plan = load_plan(f)     # the shared checks: format, robot, path, NaN/inf
        prob_info = plan.get("problem") or {}
        pfile = prob_info.get("file")
        if not pfile:
            raise PlanFileError(f"{path}: field 'problem.file' is missing; the simulator needs "
                                "the problem file for the walls and checkpoints.")
        cand = [Path(pfile), f.parent / pfile, f.parent / Path(pfile).name]
        pf = next((c for c in cand if c.is_file()), None)
        if pf is None:
            raise PlanFileError(f"{path}: its problem file {pfile!r} was not found (looked "
                                f"in {', '.join(str(c) for c in cand)}).")
        problem = load_problem(pf)
        try:
            joints = plan["path"]["joints"]
            bends = np.array([units.deg_to_rad(float(j["bend_deg"])) for j in joints])
            dirs = np.array([units.deg_to_rad(float(j.get("twist_deg", 0.0))) for j in joints])
        except (KeyError, TypeError, ValueError) as exc:
            raise PlanFileError(f"{path}: field 'path.joints' must be a list of objects with "
                                f"'bend_deg' and 'twist_deg' ({exc}).") from None
        cycles = []
        for i, c in enumerate(plan["cycles"]):
            try:
                cycles.append(Cycle(
                    segments=int(c.get("segments", c.get("joints_advanced"))),
                    bend=units.deg_to_rad(float(c.get("bend_deg", 0.0))),
                    direction=units.deg_to_rad(float(c.get("direction_deg", 0.0))),
                    fjm_order=tuple(int(x) for x in c.get("fjm_order", (1, 2, 3, 4)))))
            except (TypeError, ValueError, AttributeError) as exc:
                raise PlanFileError(f"{path}: field 'cycles[{i}]' must have 'segments', "
                                    f"'bend_deg', 'direction_deg', 'fjm_order' ({exc}).") from None
        return problem, bends, dirs, cycles, "plan"
    check_input_file(f, "problem file", hint="Give a problem .toml (or a plan .json).")
    problem = load_problem(f)
    sb = np.asarray(problem.reference_bends(), float)
    if sb.ndim != 1:
        raise BadInputError(f"{path}: the mechanics model is planar; this problem is 3D. "
                            "Simulate a 2D problem.")
    return problem, np.abs(sb), np.where(sb >= 0, 0.0, math.pi), None, "problem"


def run(args) -> int:
    from ..mechanics import load_params, simulate, strategy_order
    if getattr(args, "engine", "quasistatic") == "mujoco":
        from ..twin import simulate  # same call shape and result fields (twin.TwinResult)
    from ..schedule import Cycle
    if args.params is not None:
        from ..fileio import check_input_file
        check_input_file(args.params, "--params mechanics parameter file",
                         hint="Give the JSON that 'jsnake calibrate -o FILE' writes, or omit "
                              "--params for the packaged one.")
    problem, bends, dirs, cycles, kind = _load_input(args.file)
    params = load_params(args.params)
    if args.all_strategies:
        cols = {}
        cols["Tendon"] = simulate(problem, bends, dirs, None, mode="tdcr", params=params)
        for es in ("ES1", "ES2", "ES3", "ES4"):
            cyc = None
            if cycles is not None:
                o = strategy_order(es, problem.robot.fjm_count)
                cyc = [Cycle(c.segments, c.bend, c.direction, o) for c in cycles]
            cols[es] = simulate(problem, bends, dirs, cyc, mode="fjm", strategy=es,
                                params=params)
        if args.json:
            print(json.dumps({k: v.to_json() for k, v in cols.items()}, indent=1))
        else:
            print(f"{problem.name}: {kind} route, {len(bends)} slots, params "
                  f"{params.version}")
            print(metrics.render_table({k: v.forces for k, v in cols.items()}))
        return 0 if all(v.status == "ok" for v in cols.values()) else 1
    strategy = args.strategy
    if cycles is not None and strategy is not None:
        o = strategy_order(strategy, problem.robot.fjm_count)
        cycles = [Cycle(c.segments, c.bend, c.direction, o) for c in cycles]
    if cycles is None and strategy is None:
        strategy = "ES1"
    pred = simulate(problem, bends, dirs, cycles, mode=args.mode, strategy=strategy,
                    params=params)
    if args.json:
        print(json.dumps(pred.to_json(), indent=1))
    else:
        label = "Tendon" if args.mode == "tdcr" else (pred.strategy or "FJM")
        print(f"{problem.name}: {kind} route, {len(bends)} slots, mode {args.mode}, "
              f"params {params.version}, status {pred.status}")
        print(metrics.render_table({label: pred.forces}))
        m = pred.metrics
        print(f"lambda_FTL (last 4 segments) {m['lambda_ftl']:.3f}; shape deviation "
              f"{m['shape_deviation_pct']:.2f} % of the robot length; tip error "
              f"{units.m_to_mm(m['tip_error_m']):.2f} mm; peak wall force "
              f"{units.n_to_mn(m['peak_wall_force_n']):.0f} mN")
    if pred.status != "ok":
        if pred.diagnostics.get("error"):      # the MuJoCo twin: unstable / stalled
            print(f"jsnake simulate: {pred.diagnostics['error']}", file=sys.stderr)
            return 1
        print(f"jsnake simulate: warning: {pred.diagnostics.get('unconverged_states')} "
              "states did not reach equilibrium", file=sys.stderr)
        return 1
    return 0
