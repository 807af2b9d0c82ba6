"""Plan a custom channel with the Python API and preview it.

A J-shaped 2D channel (20 mm tube: a 40 mm lead-in, a 60 deg left arc of 110 mm
radius and a 26.9 mm lead-out, 182.1 mm in all: the length of the 12-segment body
with six 10 deg joints) with two force-sensor checkpoints is written as the same
table a problem file holds, validated with ``problem_from_dict``, searched
with OMPL (``planner.search.find_path``), optimised with CasADi when the
optimiser is available (``planner.optimize.optimize``) and previewed to a PNG.

    uv run python examples/plan_custom_channel.py [OUTDIR]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from planner import units
from planner.planfile import plan_from_search, write_plan
from planner.preview import save_preview
from planner.problem import problem_from_dict
from planner.search import find_path

CHANNEL = {
    "format": "jsnake-problem/1",
    "name": "j_channel",
    "description": "Example: a J-shaped channel, one 60 deg bend",
    "dim": 2,
    "bend_mode": "gentle",
    "margin_mm": 0.5,
    "robot": {"segment_count": 12},
    "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
    "channel": [{
        "name": "j",
        "inner_diameter_mm": 20.0,
        "pieces": [
            {"kind": "straight", "length_mm": 40.0},
            {"kind": "arc", "radius_mm": 110.0, "angle_deg": 60.0, "turn": "left"},
            {"kind": "straight", "length_mm": 26.9},
        ],
    }],
    "checkpoint": [
        {"name": "bend", "s_mm": 80.0, "inner_diameter_mm": 20.0},
        {"name": "exit", "s_mm": 160.0, "inner_diameter_mm": 20.0},
    ],
    "goal": {"at_end": True, "tolerance_mm": 2.0},
}


def main(out_dir: Path) -> int:
    problem = problem_from_dict(CHANNEL, file="<examples/plan_custom_channel.py>")
    print(f"problem {problem.name}: route {units.m_to_mm(problem.route_length):.1f} mm, "
          f"{len(problem.checkpoints)} checkpoints")
    res = find_path(problem, seed=1, time_limit=20.0)
    if not res.ok:
        print(f"search failed: {res.status} {res.diagnostics.get('violations')}")
        return 1
    print(f"search: {res.planner} {res.status} in {res.time_s:.2f} s, max bend "
          f"{units.rad_to_deg(float(res.bends.max())):.1f} deg, min clearance "
          f"{units.m_to_mm(res.min_clearance):.2f} mm")
    plan = plan_from_search(problem, res)
    compare = {}
    try:  # bends, cycles and FJM order that minimise the predicted wall force
        from hw.commands import schedule_to_json
        from planner.mechanics import simulate
        from planner.optimize import optimize
        from planner.schedule import compile_schedule
        opt = optimize(problem, res, mode="fjm")
        print(f"optimise: {opt.status}, strategy {opt.strategy}, {len(opt.cycles)} cycles, "
              f"predicted peak {opt.objective.get('force_peak_mN', float('nan')):.1f} mN")
        plan["path"]["joints"] = [
            {"bend_deg": float(units.rad_to_deg(b)), "twist_deg": float(units.rad_to_deg(g)) % 360}
            for b, g in zip(opt.bends, opt.directions, strict=True)]
        plan["path"]["points_mm"] = units.m_to_mm(opt.points).tolist()
        plan["cycles"] = [{"segments": c.segments, "fjm_order": list(c.fjm_order),
                           "bend_deg": float(units.rad_to_deg(c.bend)),
                           "direction_deg": float(units.rad_to_deg(c.direction))}
                          for c in opt.cycles]
        plan["predicted"] = opt.predicted.to_json()
        plan["schedule"] = schedule_to_json(
            compile_schedule(problem, opt.bends, opt.directions, opt.cycles))
        # the tendon-only baseline on the same path, for the preview's force panel
        tdcr = simulate(problem, opt.bends, opt.directions, mode="tdcr", strategy=None)
        compare["tdcr"] = tdcr.to_json()
    except Exception as exc:  # noqa: BLE001 - the example still previews the searched path
        print(f"optimise: skipped ({type(exc).__name__}: {exc})")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_plan(out_dir / "j_channel.plan.json", plan)
    man = save_preview(plan, problem, out_dir / "j_channel.png", compare=compare)
    print(f"wrote {out_dir / 'j_channel.plan.json'} and {out_dir / 'j_channel.png'} "
          f"(checkpoints drawn: {', '.join(man.checkpoints)})")
    return 0


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="jsnake-"))
    sys.exit(main(out))
