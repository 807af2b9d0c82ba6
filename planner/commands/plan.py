"""``jsnake plan FILE -o PLAN.json``: a pipeline of stages that builds a plan file.

Stages run in :data:`STAGES` order on one :class:`PlanContext`; each reads what earlier
stages left on the context and adds its part of the plan dict (DESIGN.md shape, file
units).  The initial pipeline is ``load -> search -> write``; the optimise and schedule
stages slot in between ``search`` and ``write``::

    STAGES = [Stage("load", ...), Stage("search", ...),
              # Stage("optimize", stage_optimize), Stage("schedule", stage_schedule),
              Stage("write", ...)]

A stage is ``fn(ctx) -> None``; it may raise a :class:`~planner.errors.JSnakeError`
(``BadInputError`` -> exit 2, others -> exit 1).  Stage-specific flags are added by
``add_arguments(parser)`` functions listed in :data:`ARGUMENT_HOOKS`.  Progress goes to
stderr, a short summary to stdout; the plan file is written atomically and only when every
stage succeeded.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import units
from ..errors import BadInputError, InfeasibleProblemError, SearchFailedError


@dataclass
class PlanContext:
    """State shared by the stages of one ``jsnake plan`` run.

    args : the argparse namespace.  problem : the loaded Problem (after "load").
    search : the SearchResult (after "search").  plan : the plan dict being built
    (file units).  results : per-stage objects for later stages (e.g. "optimize").
    timings : stage name -> wall time, s.  output : the plan file path.
    """

    args: object
    problem: object = None
    search: object = None
    plan: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    output: Path | None = None
    summary: list = field(default_factory=list)


@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[[PlanContext], None]


def progress(msg: str) -> None:
    """One progress line on stderr."""
    print(f"[plan] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- stages
def stage_load(ctx: PlanContext) -> None:
    from ..problem import load_problem

    ctx.problem = load_problem(ctx.args.file)
    p = ctx.problem
    progress(f"loaded {p.name} ({p.dim}D, {p.robot.segment_count} segments, {p.bend_mode} "
             f"{units.rad_to_deg(p.bend_limit):.0f} deg, route "
             f"{units.m_to_mm(p.route_length):.1f} mm)")


def stage_search(ctx: PlanContext) -> None:
    from .. import search
    from ..planfile import plan_from_search

    a = ctx.args
    reasons = search.diagnose(ctx.problem)
    if reasons:
        raise InfeasibleProblemError(
            f"{a.file}: the problem is infeasible for this robot, so no search was run: "
            + "; ".join(reasons) + ".", reasons=reasons)
    progress(f"searching with {a.planner}, seed {a.seed}, time limit {a.time_limit:g} s")
    res = search.find_path(ctx.problem, planner=a.planner, seed=a.seed,
                           time_limit=a.time_limit, check=False)
    ctx.search = res
    if not res.ok:
        viol = res.diagnostics.get("violations") or []
        raise SearchFailedError(
            f"{a.file}: no verified path found by {a.planner} within {a.time_limit:g} s "
            f"(seed {a.seed}, {res.diagnostics.get('candidates', 0)} candidates"
            + (f"; last candidate: {viol[0]}" if viol else "")
            + "). Try a longer --time-limit, another --seed or --planner.",
            status=res.status)
    ctx.plan = plan_from_search(ctx.problem, res)
    ctx.summary.append(
        f"path: {res.n} joints, max bend {units.rad_to_deg(float(res.bends.max())):.2f} deg "
        f"(limit {units.rad_to_deg(ctx.problem.bend_limit):.0f}), min clearance "
        f"{units.m_to_mm(res.min_clearance):.2f} mm (margin "
        f"{units.m_to_mm(ctx.problem.margin):.2f}), tip error "
        f"{units.m_to_mm(res.tip_error):.2f} mm, length {units.m_to_mm(res.length):.1f} mm")
    ctx.summary.append(f"search: {res.planner} seed {res.seed}, {res.time_s:.3f} s, "
                       f"{res.status}")


def stage_write(ctx: PlanContext) -> None:
    from ..planfile import write_plan

    ctx.plan.setdefault("solver", {})["stage_times_s"] = {
        k: round(v, 6) for k, v in ctx.timings.items()}
    write_plan(ctx.output, ctx.plan)
    ctx.summary.append(f"wrote {ctx.output}")


#: The pipeline, in order.  Later stages (optimise, schedule) go before "write".
STAGES: list[Stage] = [
    Stage("load", stage_load),
    Stage("search", stage_search),
    Stage("write", stage_write),
]

#: ``fn(parser)`` hooks adding stage-specific flags.
ARGUMENT_HOOKS: list[Callable] = []


# ----------------------------------------------------------------------------- optimise +
# schedule stages (engineer O: planner/optimize.py, planner/schedule.py)
def _optimize_arguments(p) -> None:
    p.add_argument("--mode", choices=["fjm", "tdcr"], default="fjm",
                   help="fjm: FJM-assisted FTL (default); tdcr: the tendon-only baseline "
                        "(no FJM commands)")
    p.add_argument("--strategy", default="auto",
                   help="FJM extension strategy ES1..ES4 (which FJM goes first), or 'auto' "
                        "to pick the one with the lowest predicted force (default)")
    p.add_argument("--solver", default="ipopt",
                   help="CasADi NLP solver by name (default ipopt; also feasiblesqpmethod, "
                        "sqpmethod)")
    p.add_argument("--max-cycle-segments", type=int, default=4,
                   help="most segments one FTL cycle may advance (default 4)")
    p.add_argument("--partitions", choices=["dp", "single", "exhaustive"], default="dp",
                   help="cycle partitions tried: DP candidates (default), one segment per "
                        "cycle, or every composition (slow; for measurement)")


def stage_optimize(ctx: PlanContext) -> None:
    from .. import optimize as O
    from ..planfile import plan_add_optimized

    a = ctx.args
    strategy = None if str(a.strategy).lower() == "auto" else str(a.strategy).upper()
    if strategy is not None:
        O.strategy_order(strategy, ctx.problem.robot.fjm_count)   # BadInputError if wrong
    if a.max_cycle_segments < 1:
        raise BadInputError(f"--max-cycle-segments must be >= 1, not {a.max_cycle_segments}.")
    progress(f"optimising bends and cycles ({a.solver}, mode {a.mode})")
    res = O.optimize(ctx.problem, ctx.search, mode=a.mode, solver=a.solver,
                     strategy=strategy or "ES1", partitions=a.partitions,
                     max_cycle_segments=a.max_cycle_segments, simulate=False,
                     progress=progress)
    t0 = time.perf_counter()
    # discrete choices by the full simulation (partition shortlist, FJM order)
    res = O.choose_by_simulation(ctx.problem, res, progress=progress,
                                 strategies=None if strategy is None else [strategy])
    if res.predicted is None:
        res.predicted = O.predict(ctx.problem, res.bends, res.directions, res.cycles,
                                  mode=a.mode, strategy=res.strategy if a.mode == "fjm"
                                  else "ES1")
    tdcr = None
    if a.mode == "fjm":
        tdcr = O.predict(ctx.problem, res.bends, res.directions, res.cycles, mode="tdcr")
    res.solver["simulate_time_s"] = time.perf_counter() - t0
    ctx.results["optimize"] = res
    ctx.results["tendon_only"] = tdcr
    plan_add_optimized(ctx.plan, ctx.problem, res, tendon_only=tdcr)
    s = res.solver
    ctx.summary.append(
        f"optimise: {s['name']} {s['status']}, {len(res.cycles)} cycles "
        f"{list(res.partition)}, strategy {res.strategy}; NLP build "
        f"{s['build_time_s'] * 1e3:.0f} ms, {s['n_solves']} solves "
        f"{s['solve_time_total_s'] * 1e3:.0f} ms (chosen solve "
        f"{s['solve_time_s'] * 1e3:.0f} ms), simulation {s['simulate_time_s'] * 1e3:.0f} ms, "
        f"force model {s['force_model']}")
    mb = units.rad_to_deg(float(res.bends.max()))
    ctx.summary.append(f"optimised path: max bend {mb:.2f} deg, min clearance "
                       f"{units.m_to_mm(res.diagnostics['min_clearance_m']):.2f} mm, tip error "
                       f"{units.m_to_mm(res.diagnostics['tip_error_m']):.2f} mm")
    pred = res.predicted
    if pred is not None:
        line = (f"predicted peak wall force: {a.mode} "
                f"{1e3 * pred.metrics['peak_wall_force_n']:.1f} mN")
        if tdcr is not None:
            line += f" vs tendon-only {1e3 * tdcr.metrics['peak_wall_force_n']:.1f} mN"
        ctx.summary.append(line)
    else:
        ctx.summary.append(f"predicted peak wall force: not available (the mechanics model is "
                           f"planar); NLP objective {res.objective['force_peak_mN']:.1f} mN "
                           f"({s['force_model']})")


def stage_schedule(ctx: PlanContext) -> None:
    from .. import schedule as S
    from ..planfile import plan_add_schedule

    res = ctx.results["optimize"]
    sched = S.compile_schedule(ctx.problem, res.bends, res.directions, res.cycles,
                               mode=res.mode)        # interlocks checked inside
    dur = S.schedule_duration(sched, ctx.problem.robot)
    ctx.results["schedule"] = sched
    plan_add_schedule(ctx.plan, sched, dur)
    n_sw = ctx.plan["execution"]["jam_switches"]
    ctx.summary.append(f"schedule: {len(sched)} commands, {len(res.cycles)} cycles, "
                       f"{n_sw} jam switches, duration {dur:.1f} s (interlocks passed)")
    progress(f"schedule compiled: {len(sched)} commands, {dur:.1f} s")



def insert_stage(stage: Stage, *, before: str = "write") -> None:
    """Insert ``stage`` into :data:`STAGES` before the stage named ``before``."""
    names = [s.name for s in STAGES]
    STAGES.insert(names.index(before), stage)


insert_stage(Stage("optimize", stage_optimize))
insert_stage(Stage("schedule", stage_schedule))
ARGUMENT_HOOKS.append(_optimize_arguments)


# ----------------------------------------------------------------------------- CLI
def register(sub) -> None:
    from ..search import DEFAULT_PLANNER, DEFAULT_TIME_LIMIT, PLANNERS

    p = sub.add_parser(
        "plan", help="search, optimise and schedule a plan for a problem file",
        description="Plan a path for a problem file and write the plan JSON.  Stages: "
                    + " -> ".join(s.name for s in STAGES) + ".  Infeasible problems are "
                    "diagnosed before any search (exit 2).")
    p.add_argument("file", help="problem file (TOML)")
    p.add_argument("-o", "--output", default=None,
                   help="plan file to write (default: <problem file stem>.plan.json)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--planner", default=DEFAULT_PLANNER, choices=list(PLANNERS),
                   help=f"OMPL control planner (default {DEFAULT_PLANNER})")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT,
                   help=f"search time limit in s (default {DEFAULT_TIME_LIMIT:g})")
    p.add_argument("--stop-after", default=None, metavar="STAGE",
                   choices=[s.name for s in STAGES if s.name not in ("load", "write")],
                   help="run the stages up to STAGE, then write the plan so far (one of "
                        + ", ".join(s.name for s in STAGES if s.name not in ("load", "write"))
                        + ")")
    for hook in ARGUMENT_HOOKS:
        hook(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if not args.time_limit > 0:
        raise BadInputError(f"--time-limit must be a positive number of seconds, not "
                            f"{args.time_limit:g}.")
    out = Path(args.output) if args.output else Path(Path(args.file).stem + ".plan.json")
    ctx = PlanContext(args=args, output=out)
    stop = getattr(args, "stop_after", None)
    skipping = False
    for stage in STAGES:
        if skipping and stage.name != "write":
            continue
        t0 = time.perf_counter()
        stage.run(ctx)
        ctx.timings[stage.name] = time.perf_counter() - t0
        if stage.name == stop:
            skipping = True
    for line in ctx.summary:
        print(line)
    return 0
