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

The optimise stage never writes a plan that failed the independent check: when the
optimisation fails (no candidate solved, or none passed the check), ``--on-optimize-failure
search-path`` (default) plans the verified search path, one segment per cycle, and says so
on stderr, in the summary (WARNING lines), in ``solver.optimize`` (``status`` /
``result`` "search_path", ``optimize_failure``) and in ``path.source`` ("search");
``--on-optimize-failure fail`` exits 1 and writes nothing.  ``predicted`` carries both
modes' forces of the planned path (the plan's mode, plus ``tendon_only`` or ``fjm``, and
``compare``), so the preview and the summary compare them without re-simulating.

``--effort fast`` runs the optimiser's cheaper search (``planner.optimize.EFFORTS``: one
warm start, a capped partition local search, one refinement step); the default ``full``
is the search that gave the lowest predicted forces (``bench/plan.md``, "Effort").  The
plan records it in ``solver.optimize.effort``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import units
from ..errors import BadInputError, InfeasibleProblemError, JSnakeError, SearchFailedError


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
    p.add_argument("--solver-option", action="append", default=[], metavar="KEY=VALUE",
                   help="option for the NLP solver, e.g. ipopt.max_iter=50 (repeatable)")
    p.add_argument("--force-model", choices=["simulation", "core", "clearance"],
                   default="simulation",
                   help="the NLP's wall-force objective (2D problems): the simulator's "
                        "prediction linearised by finite differences (simulation, default), "
                        "the CasADi force core (core: fast, but it disagrees with the "
                        "simulation, bench/plan.md) or the clearance stand-in; 3D problems "
                        "always use the clearance stand-in")
    p.add_argument("--max-cycle-segments", type=int, default=4,
                   help="most segments one FTL cycle may advance (default 4)")
    p.add_argument("--partitions", choices=["dp", "single", "exhaustive"], default="dp",
                   help="cycle partitions tried: DP candidates (default), one segment per "
                        "cycle, or every composition (slow; for measurement)")
    # the keys of planner.optimize.EFFORTS (not imported here: it loads CasADi)
    p.add_argument("--effort", choices=["fast", "full"], default="full",
                   help="optimiser effort: full (default: the search that gave the lowest "
                        "predicted forces measured) or fast (one warm start, a shorter "
                        "partition search, one refinement step: less time for plans whose "
                        "predicted peak may be higher; the trade "
                        "is measured in bench/plan.md, table 'Effort'); recorded in "
                        "solver.optimize.effort")
    p.add_argument("--on-optimize-failure", choices=["search-path", "fail"],
                   default="search-path",
                   help="when no optimised plan passes the independent check: plan the "
                        "verified search path, one segment per cycle, and say so in the "
                        "summary and in solver.optimize (search-path, default), or exit 1 "
                        "without writing a plan (fail)")


def parse_solver_options(items) -> dict:
    """``["ipopt.max_iter=50", "tol=1e-6"]`` -> ``{"ipopt": {"max_iter": 50}, "tol": 1e-6}``
    (values parsed as int, float, true/false, else kept as strings)."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise BadInputError(f"--solver-option {item!r}: expected KEY=VALUE, e.g. "
                                "ipopt.max_iter=50.")
        key, val = item.split("=", 1)
        key = key.strip()
        v: object = val.strip()
        for conv in (int, float):
            try:
                v = conv(val)
                break
            except ValueError:
                pass
        if isinstance(v, str) and v.lower() in ("true", "false"):
            v = v.lower() == "true"
        parts = [k for k in key.split(".") if k]
        if not parts:
            raise BadInputError(f"--solver-option {item!r}: the key is empty.")
        d = out
        for k in parts[:-1]:
            d = d.setdefault(k, {})
            if not isinstance(d, dict):
                raise BadInputError(f"--solver-option {item!r} conflicts with an earlier "
                                    "option of the same name.")
        d[parts[-1]] = v
    return out


def _peak_mN(pred) -> float:
    return 1e3 * float(pred.metrics["peak_wall_force_n"])


def _optimise_and_predict(ctx, O, strategy, opts, policy):
    """The optimise stage's work (inside an active SimPool): returns
    (result, FJM-assisted prediction, tendon-only prediction, t0 of the simulations)."""
    from ..errors import SolveFailedError

    a = ctx.args
    progress(f"optimise: bends and cycles ({a.solver}, mode {a.mode})")
    failure = None
    kind = getattr(a, "force_model", "simulation")
    fmodel = O.default_force_model(ctx.problem, a.mode, len(ctx.search.bends), kind=kind)
    try:
        res = O.optimize(ctx.problem, ctx.search, mode=a.mode, solver=a.solver,
                         force_model=fmodel,
                         strategy=strategy or "ES1", partitions=a.partitions,
                         max_cycle_segments=a.max_cycle_segments, simulate=False,
                         solver_options=opts or None, progress=progress,
                         raise_on_failure=False, effort=getattr(a, "effort", "full"))
    except SolveFailedError as exc:       # e.g. the solver plugin raised
        res = None
        failure = {"status": exc.diagnostics.get("status", "failed"), "message": exc.message}
    if res is not None and res.status != "optimal":
        failure = {"status": res.status, "message": res.diagnostics.get("message", ""),
                   "violations": list(res.diagnostics.get("violations") or []),
                   "rejected": res.diagnostics.get("rejected", []),
                   "solver_status": res.solver.get("status")}
    t0 = time.perf_counter()
    if failure is not None:
        progress(f"optimise FAILED ({failure['status']}): {failure['message']}")
        if policy == "fail":
            raise SolveFailedError(
                f"{a.file}: {failure['message'] or 'the optimisation failed'} No plan was "
                "written (--on-optimize-failure fail); the default, search-path, plans the "
                "verified search path instead.",
                **{k: v for k, v in failure.items() if k != "message"})
        res = O.search_path_result(ctx.problem, ctx.search, mode=a.mode,
                                   strategy=strategy or "ES1",
                                   reason="--on-optimize-failure search-path: the "
                                          "optimisation failed (" + failure["status"] + ")",
                                   failure=failure)
        progress("optimise: using the VERIFIED SEARCH PATH instead (one segment per cycle, "
                 f"strategy {res.strategy}); reported in solver.optimize")
        ctx.summary.append(f"WARNING: optimisation failed ({failure['status']}): "
                           f"{failure['message']}")
        ctx.summary.append("WARNING: this plan is the verified search path, one segment per "
                           "cycle (--on-optimize-failure search-path), not an optimised plan")
    else:
        # discrete choices by the full simulation (partition shortlist, FJM order)
        progress("optimise: discrete choices by simulation (partition shortlist"
                 + (", FJM order ES1..ES4)" if strategy is None and a.mode == "fjm" else ")"))
        res = O.choose_by_simulation(
            ctx.problem, res, progress=progress, companion=True,
            strategies=None if strategy is None else [strategy],
            explore=O.EFFORTS[getattr(a, "effort", "full")].get("explore"))
    # the other mode on the same path and cycles, so the plan carries both predictions
    order = O.strategy_order(strategy or "ES1", ctx.problem.robot.fjm_count)
    fcyc = [O.Cycle(segments=c.segments, bend=c.bend, direction=c.direction,
                    fjm_order=order) for c in res.cycles]
    if res.predicted is None:       # the search path: both modes in parallel
        O.prefetch(ctx.problem, res.bends, res.directions, res.cycles, mode="tdcr")
        O.prefetch(ctx.problem, res.bends, res.directions, fcyc, mode="fjm",
                   strategy=strategy or "ES1")
        res.predicted = O.predict(ctx.problem, res.bends, res.directions, res.cycles,
                                  mode=a.mode, strategy=res.strategy if a.mode == "fjm"
                                  else "ES1")
    if a.mode == "fjm":
        other = O.predict(ctx.problem, res.bends, res.directions, res.cycles, mode="tdcr")
        fjm_pred, tdcr_pred = res.predicted, other
    else:
        other = O.predict(ctx.problem, res.bends, res.directions, fcyc, mode="fjm",
                          strategy=strategy or "ES1")
        fjm_pred, tdcr_pred = other, res.predicted
    return res, fjm_pred, tdcr_pred, t0


def stage_optimize(ctx: PlanContext) -> None:
    from .. import optimize as O
    from ..planfile import plan_add_optimized

    a = ctx.args
    strategy = None if str(a.strategy).lower() == "auto" else str(a.strategy).upper()
    if strategy is not None:
        O.strategy_order(strategy, ctx.problem.robot.fjm_count)   # BadInputError if wrong
    if a.max_cycle_segments < 1:
        raise BadInputError(f"--max-cycle-segments must be >= 1, not {a.max_cycle_segments}.")
    opts = parse_solver_options(getattr(a, "solver_option", []))
    policy = getattr(a, "on_optimize_failure", "search-path")
    # the full simulations of the discrete choices run in forked workers (SimPool); the
    # naive plan's simulation starts now, beside the NLP
    with O.SimPool() as pool:
        O.prefetch_reference(ctx.problem, a.mode, strategy or "ES1")
        res, fjm_pred, tdcr_pred, t0 = _optimise_and_predict(ctx, O, strategy, opts, policy)
        workers = pool.workers
    res.solver["simulate_time_s"] = time.perf_counter() - t0
    res.solver["policy_on_failure"] = policy
    res.solver.setdefault("effort", getattr(a, "effort", "full"))
    res.solver["simulation_workers"] = workers
    res.solver["simulations"] = {k: (round(v, 6) if isinstance(v, float) else v)
                                 for k, v in O.PREDICT_STATS.items()}
    ctx.results["optimize"] = res
    ctx.results["tendon_only"] = tdcr_pred
    ctx.results["fjm"] = fjm_pred
    plan_add_optimized(ctx.plan, ctx.problem, res, tendon_only=tdcr_pred if a.mode == "fjm"
                       else None, fjm=fjm_pred if a.mode == "tdcr" else None)
    s = res.solver
    if res.status == "optimal":
        ctx.summary.append(
            f"optimise: {s['name']} {s['status']}, {len(res.cycles)} cycles "
            f"{list(res.partition)}, strategy {res.strategy} "
            f"(source {s.get('chosen_source', 'nlp')}); NLP build "
            f"{s['build_time_s'] * 1e3:.0f} ms, {s['n_solves']} solves "
            f"{s['solve_time_total_s'] * 1e3:.0f} ms (chosen solve "
            f"{s['solve_time_s'] * 1e3:.0f} ms), simulations {s['simulate_time_s'] * 1e3:.0f} "
            f"ms, force model {s['force_model']}")
        rej = (s.get("verification") or {}).get("rejected") or []
        if rej:
            ctx.summary.append(f"note: the independent check rejected {len(rej)} NLP "
                               f"candidate(s) ({rej[0]['violations'][0]}); the plan is the "
                               "best candidate that passed")
    else:
        ctx.summary.append(f"plan source: verified search path ({len(res.cycles)} cycles, "
                           f"strategy {res.strategy}); simulations "
                           f"{s['simulate_time_s'] * 1e3:.0f} ms")
    mb = units.rad_to_deg(float(res.bends.max()))
    ctx.summary.append(f"planned path: max bend {mb:.2f} deg, min clearance "
                       f"{units.m_to_mm(res.diagnostics['min_clearance_m']):.2f} mm, tip error "
                       f"{units.m_to_mm(res.diagnostics['tip_error_m']):.2f} mm")
    if fjm_pred is not None and tdcr_pred is not None:
        f, t = _peak_mN(fjm_pred), _peak_mN(tdcr_pred)
        ratio = f"{t / f:.1f}x" if f > 0 else "n/a"
        ctx.summary.append(f"predicted peak wall force: FJM-assisted {f:.1f} mN vs tendon-only "
                           f"{t:.1f} mN (tendon-only / FJM {ratio}; this plan: {a.mode})")
        base = _tendon_only_baseline(ctx.problem, O)
        if base is not None:
            # the paper's tendon-only baseline: the same channel driven as a plain TDCR
            # along its centre line, one segment per cycle (the plan's own cycles run
            # tendon-only steer several joints with one pull, which no TDCR would do)
            bp = float(units.n_to_mn(base.metrics["peak_wall_force_n"]))
            ctx.plan["predicted"]["tendon_only_naive"] = {
                "peak_mN": bp, "mean_mN": float(units.n_to_mn(base.metrics["mean_wall_force_n"])),
                "status": base.status,
                "note": "the problem's centre line (reference bends), one segment per cycle, "
                        "as a tendon-only robot"}
            r2 = f"{bp / f:.1f}x" if f > 0 else "n/a"
            ctx.summary.append(f"tendon-only baseline (centre line, one segment per cycle): "
                               f"{bp:.1f} mN (baseline / FJM-assisted plan {r2})")
    else:
        obj = res.objective.get("force_peak_mN", float("nan"))
        ctx.summary.append("predicted peak wall force: not available (the mechanics model is "
                           f"planar); NLP objective {obj:.1f} mN ({s.get('force_model')})")


def _tendon_only_baseline(problem, O):
    """The naive plan (reference bends, one segment per cycle) simulated tendon-only, or
    None (3D, or no reference bends)."""
    if problem.dim != 2:
        return None
    try:
        th, g, cyc, _ref = O.naive_plan(problem)
    except JSnakeError:          # a problem whose reference route gives no naive plan
        return None
    return O.predict(problem, th, g, cyc, mode="tdcr", record_rects=False)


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
    run_names = [s.name for s in STAGES]
    if stop is not None:
        run_names = run_names[:run_names.index(stop) + 1] + ["write"]
    for stage in STAGES:
        if skipping and stage.name != "write":
            continue
        if stage.name not in ("load", "write"):
            progress(f"stage {run_names.index(stage.name)}/{len(run_names) - 2}: {stage.name}")
        t0 = time.perf_counter()
        stage.run(ctx)
        ctx.timings[stage.name] = time.perf_counter() - t0
        if stage.name == stop:
            skipping = True
    for line in ctx.summary:
        print(line)
    return 0
