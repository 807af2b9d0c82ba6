"""``jsnake run [PROBLEM...] [-o OUTDIR]``: the whole job on bundled (or given) problems.

For every problem file (default: every ``problems/*.toml``, not ``problems/bad/``):

1. **plan** it (search, optimise, schedule: the same code as ``jsnake plan``)
   -> ``OUTDIR/<name>/plan.json``;
2. **preview** the plan -> ``OUTDIR/<name>/preview.png`` (``--animate``: also a GIF);
3. **execute** the schedule on the built-in board emulator (a real pseudo-terminal,
   the real driver and protocol), time-scaled so that it takes seconds
   (``--time-scale``, default ``auto``: about ``--target-s`` seconds per problem),
   with checkpoint force sensors fed by the mechanics model's prediction of the plan
   -> ``OUTDIR/<name>/journal.jsonl``;
4. **report** the journal -> ``OUTDIR/<name>/report.png``.

A progress line per stage goes to stderr; a summary table to stdout (``--json``:
the same as JSON).  Exit code: 0 when every problem went through, 2 when the only
failures were bad input (a malformed or infeasible problem file), 1 otherwise.
Each problem is worked in ``OUTDIR/.<name>.partial/`` and swapped in for
``OUTDIR/<name>/`` only when all four stages are done, so the previous outputs are
never mixed with or lost to a failed attempt; a failed (or interrupted) attempt's
files are kept in ``OUTDIR/<name>.failed/``.  A failed problem does not stop the
others.  Bad paths and numbers are refused before any work (exit 2).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import units
from ..errors import BadInputError, ExecutionError, JSnakeError
from ..settings import env_flag

ROOT = Path(__file__).resolve().parents[2]


def bundled_problems(root: Path | None = None) -> list[Path]:
    """Every bundled problem file: ``problems/*.toml`` (``problems/bad/`` excluded)."""
    root = Path(root) if root is not None else _problems_dir()
    return sorted(p for p in root.glob("*.toml") if p.is_file())


def _problems_dir() -> Path:
    for cand in (Path.cwd() / "problems", ROOT / "problems"):
        if cand.is_dir():
            return cand
    return Path("problems")


# --------------------------------------------------------------------------- sensors
class PredictedSensors:
    """Emulator sensor model: checkpoint forces (mN) from a mechanics prediction.

    ``model(board_state, t) -> {name: mN}`` (the :class:`hw.emulator.Emulator`
    interface).  The board's base position ``b`` (mm) gives the deployed length
    ``b / L`` in slots (``planner.schedule``: base = m L); the reading of a ring is
    the total force all segments exert on it (a single-axis sensor, paper Sec. V-B)
    in the prediction's states at that deployed length, linearly interpolated
    between the neighbouring deployed lengths (mean over the states that share one).
    """

    def __init__(self, prediction, ring_names, segment_length_m: float):
        steps = [s for s in prediction.steps if np.asarray(s.ring_force).size]
        self.names = list(ring_names)
        self.L_mm = float(units.m_to_mm(segment_length_m))
        if not steps:
            self.ell = np.zeros(1)
            self.force = np.zeros((1, len(self.names)))
            return
        ell = np.array([float(s.ell) for s in steps])
        tot = np.array([np.asarray(s.ring_force, float).sum(axis=1) for s in steps])  # N
        keys = np.unique(np.round(ell, 6))
        self.ell = keys
        self.force = np.array([units.n_to_mn(tot[np.isclose(np.round(ell, 6), k)].mean(axis=0))
                               for k in keys])                             # (K, n_rings) mN

    def __call__(self, board_state: dict, t: float) -> dict:
        base = float((board_state.get("positions_mm") or {}).get("base", 0.0))
        e = base / self.L_mm
        return {n: float(np.interp(e, self.ell, self.force[:, k]))
                for k, n in enumerate(self.names)}


# --------------------------------------------------------------------------- plan
def reference_plan(problem, *, mode: str = "fjm", strategy: str = "ES1") -> dict:
    """A plan that follows the problem's designed bends (``Problem.reference_bends``),
    one slot per cycle, compiled and predicted like a real plan (no search and no
    optimisation).  The DESIGN.md plan shape, file units."""
    from .. import kinematics as kin
    from ..mechanics import simulate, strategy_order
    from ..schedule import Cycle, compile_schedule, schedule_duration
    ref = np.asarray(problem.reference_bends(), dtype=float)
    if problem.dim == 2:
        bends, dirs = kin.signed_to_bends(ref)
    else:
        bends, dirs = kin.from_bend_vector(ref)
    d = np.asarray(problem.entry.direction, float)
    u = np.asarray(problem.entry.reference, float)
    fk = kin.forward_kinematics(problem.robot, bends, dirs, entry_position=problem.entry.position,
                                entry_rotation=np.column_stack([u, np.cross(d, u), d]))
    order = strategy_order(strategy) if mode == "fjm" else ()
    cycles = [Cycle(segments=1, bend=float(b), direction=float(g), fjm_order=order or (1, 2, 3, 4))
              for b, g in zip(bends, dirs, strict=True)]
    sched = compile_schedule(problem, bends, dirs, cycles, mode=mode)
    from hw.commands import schedule_to_json
    pred = simulate(problem, bends, dirs, cycles, mode=mode,
                    strategy=strategy if mode == "fjm" else None)
    from ..geometry import chain_clearance
    clear = chain_clearance(problem, fk.points, problem.robot.radius)
    return {
        "format": "jsnake-plan/1",
        "robot": problem.robot.to_mm_dict(),
        "problem": {"name": problem.name, "sha256": problem.sha256, "file": problem.file,
                    "dim": int(problem.dim), "bend_mode": problem.bend_mode},
        "path": {"joints": [{"bend_deg": float(units.rad_to_deg(b)),
                             "twist_deg": float(units.rad_to_deg(g)) % 360.0}
                            for b, g in zip(bends, dirs, strict=True)],
                 "points_mm": units.m_to_mm(fk.points).tolist(),
                 "min_clearance_mm": float(units.m_to_mm(float(np.min(clear)))),
                 "clearances_mm": units.m_to_mm(np.asarray(clear)).tolist(),
                 "length_mm": float(units.m_to_mm(
                     float(np.linalg.norm(np.diff(fk.points, axis=0), axis=1).sum())))},
        "cycles": [{"segments": c.segments, "bend_deg": float(units.rad_to_deg(c.bend)),
                    "direction_deg": float(units.rad_to_deg(c.direction)),
                    "fjm_order": list(order)} for c in cycles],
        "predicted": pred.to_json(),
        "schedule": schedule_to_json(sched),
        "duration_s": float(schedule_duration(sched, problem.robot)),
        "solver": {"status": "reference (designed bends, no search/optimisation)",
                   "search": {"planner": "reference", "seed": 0, "time_s": 0.0,
                              "status": "reference"}},
    }


def make_plan(problem_path: Path, args) -> dict:
    """Plan a problem with the same code as ``jsnake plan`` (its stage pipeline, its flag
    defaults; every stage but "write"), or with ``--reference`` from the problem's
    designed bends.  Returns the plan dict."""
    from ..problem import load_problem
    if getattr(args, "reference", False):
        return reference_plan(load_problem(problem_path), mode=args.mode,
                              strategy=args.strategy or "ES1")
    from ..cli import build_parser
    from . import plan as plan_cmd
    parser = build_parser()
    known = set()
    for action in parser._subparsers._group_actions:  # the 'plan' subparser's own flags
        sub = action.choices.get("plan")
        if sub is not None:
            known = {o for a in sub._actions for o in a.option_strings}
    argv = ["plan", str(problem_path), "--seed", str(args.seed)]
    if "--mode" in known:
        argv += ["--mode", args.mode]
    if args.strategy and "--strategy" in known:
        argv += ["--strategy", args.strategy]
    ctx = plan_cmd.PlanContext(args=parser.parse_args(argv))
    for stage in plan_cmd.STAGES:
        if stage.name == "write":
            continue
        t = time.perf_counter()
        stage.run(ctx)
        ctx.timings[stage.name] = time.perf_counter() - t
    ctx.plan.setdefault("solver", {})["stage_times_s"] = {
        k: round(v, 6) for k, v in ctx.timings.items()}
    return ctx.plan


def _write_json_atomic(path: Path, data: dict) -> None:
    """A plan through ``planner.planfile.write_plan`` (validated), anything else through
    :func:`planner.fileio.atomic_write_json`."""
    from ..fileio import atomic_write_json
    from ..planfile import write_plan
    if str(data.get("format", "")).startswith("jsnake-plan"):
        write_plan(path, data)
    else:
        atomic_write_json(path, data, indent=1)


# --------------------------------------------------------------------------- execute
def execute_on_emulator(plan: dict, problem, journal: Path, *, time_scale: float,
                        sensors=None, progress=None, sensor_hz: float = 2.0):
    """Run the plan's schedule on a fresh emulator through the real driver.

    ``sensors``: the emulator's sensor model (e.g. :class:`PredictedSensors`); the
    driver polls the board's sensors ``sensor_hz`` times per second of board time while
    it streams and journals the readings as ``sensors`` records.  The emulator's time
    scale is appended to the journal (an ``emulator`` record) so that reports show
    board time.  Returns (ExecResult, number of ``sensors`` records in the journal).
    """
    import inspect

    from hw.commands import schedule_from_json
    from hw.driver import Driver
    from hw.emulator import Emulator
    from hw.errors import HwError
    from hw.journal import Journal, read_records

    from ..schedule import board_table
    schedule = schedule_from_json(plan.get("schedule") or [])
    if not schedule:
        raise BadInputError(f"the plan for '{problem.name}' has no schedule (the plan stages "
                            "did not compile one); use --reference to run the problem's "
                            "designed bends.")
    journal.unlink(missing_ok=True)
    kwargs = {"time_scale": time_scale, "table": board_table(problem.robot)}
    if sensors is not None:
        kwargs["sensor_model"] = sensors
    period = max(0.01, min(1.0, time_scale / sensor_hz)) if time_scale > 0 else 0.01
    with Emulator(**kwargs) as emu:
        with Driver(emu.path) as drv:
            extra = {}
            if sensors is not None and "sensor_period_s" in inspect.signature(
                    drv.execute).parameters:
                extra["sensor_period_s"] = period
            try:
                result = drv.execute(schedule, journal_path=str(journal), progress=progress,
                                     home_first=True, **extra)
            except HwError as exc:
                if exc.exit_code == 2:
                    raise BadInputError(exc.message) from exc
                raise ExecutionError(exc.message) from exc
    with Journal.open_existing(str(journal)) as j:
        j.append("emulator", time_scale=time_scale, note="jsnake run: built-in emulator")
    n = sum(1 for r in read_records(str(journal)) if r.get("type") == "sensors")
    return result, n


# --------------------------------------------------------------------------- CLI
@dataclass
class Outcome:
    problem: str
    status: str = "ok"
    error: str = ""
    exit_code: int = 0
    cycles: int | None = None
    plan_duration_s: float | None = None
    exec_s: float | None = None
    time_scale: float | None = None
    peak_fjm_mN: float | None = None
    peak_tdcr_mN: float | None = None
    measured_peak_mN: float | None = None
    files: dict = field(default_factory=dict)
    times: dict = field(default_factory=dict)


def register(sub) -> None:
    p = sub.add_parser(
        "run", help="the whole job: plan, preview and execute (emulator) every given problem",
        description="The whole job on each problem: plan it, preview the plan, execute the "
                    "schedule on the built-in board emulator (time-scaled: seconds, not "
                    "minutes) with force sensors fed by the mechanics model, journal it "
                    "and plot the report.  Default: every bundled problem (problems/*.toml).")
    p.add_argument("problems", nargs="*", metavar="PROBLEM",
                   help="problem files (default: every problems/*.toml, not problems/bad/)")
    p.add_argument("-o", "--out-dir", "--output", dest="out_dir", default="runs",
                   help="output directory; each problem gets OUTDIR/<name>/ (default: runs)")
    p.add_argument("--time-scale", default="auto",
                   help="emulator time scale (1 = real time, 0.01 = 100x faster, 0 = "
                        "instant) or 'auto' (default): about --target-s seconds per problem")
    p.add_argument("--target-s", type=float, default=4.0,
                   help="execution wall time per problem for --time-scale auto (default 4)")
    p.add_argument("--mode", choices=("fjm", "tdcr"), default="fjm",
                   help="FJM-assisted (default) or tendon-only operation")
    p.add_argument("--strategy", choices=("ES1", "ES2", "ES3", "ES4"), default=None,
                   help="FJM extension strategy (default: the planner's choice)")
    p.add_argument("--seed", type=int, default=0, help="planner seed (default 0)")
    p.add_argument("--reference", action="store_true",
                   help="plan from each problem's designed bends instead of search + "
                        "optimisation (fast; for problems that define them)")
    p.add_argument("--animate", action="store_true", help="also write preview.gif")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _parse_scale(text: str) -> float | None:
    if str(text).lower() == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (math.isfinite(v) and v >= 0):
        raise BadInputError(f"--time-scale {text}: expected 'auto' or a number >= 0 "
                            "(1 = real time, 0.01 = 100x faster).")
    return v


class _Progress:
    """Progress display on stderr (a rewritten line on a terminal, plain lines otherwise)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0

    def stage(self, head: str, msg: str) -> None:
        self._end_line()
        print(f"{head} {msg}", file=self.stream, flush=True)

    def exec_cb(self, head: str):
        def cb(p):
            now = time.monotonic()
            last = p.done >= p.total
            if self.tty:
                bar = "#" * int(30 * p.done / max(p.total, 1))
                self.stream.write(f"\r{head} execute [{bar:<30}] {p.done}/{p.total} "
                                  f"cycle {p.cycle if p.cycle is not None else '-'}  ")
                self.stream.flush()
                self._open = True
            elif last or now - self._last > 1.0:
                print(f"{head} execute {p.done}/{p.total} steps"
                      + (f" (cycle {p.cycle})" if p.cycle is not None else ""),
                      file=self.stream, flush=True)
                self._last = now
        return cb

    def _end_line(self) -> None:
        if self.tty and getattr(self, "_open", False):
            self.stream.write("\n")
            self._open = False


def _peak(forces: dict | None) -> float | None:
    vals = [v for row in (forces or {}).values() for v in (row or {}).values()
            if isinstance(v, (int, float))]
    return max(vals) if vals else None


def run_problem(path: Path, out_root: Path, args, prog: _Progress, head: str) -> Outcome:
    """Plan, preview, execute and report one problem; never raises (see Outcome)."""
    from ..preview import plan_predictions
    from ..problem import load_problem
    from .preview import comparison_predictions, make_preview
    from .report import make_report
    oc = Outcome(problem=Path(path).stem)
    stage = None
    try:
        problem = load_problem(path)
        oc.problem = problem.name
        final = out_root / problem.name
        if final.exists() and not final.is_dir():
            raise BadInputError(f"-o {out_root}: '{final}' is a file, but problem "
                                f"'{problem.name}' needs a folder there; move the file away "
                                "or choose another -o folder.")
        out = stage = out_root / f".{problem.name}.partial"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        t = time.perf_counter()
        prog.stage(head, "plan ...")
        plan = make_plan(Path(path), args)
        _write_json_atomic(out / "plan.json", plan)
        oc.files["plan"] = str(out / "plan.json")
        oc.times["plan_s"] = time.perf_counter() - t
        oc.cycles = len(plan.get("cycles") or [])
        from ..preview import schedule_duration_s
        oc.plan_duration_s = schedule_duration_s(plan)
        prog.stage(head, f"plan ok: {oc.cycles} cycles, "
                         f"{(oc.plan_duration_s or 0) / 60:.1f} min on the robot "
                         f"({oc.times['plan_s']:.1f} s)")

        t = time.perf_counter()
        preds = plan_predictions(plan)
        sims: dict = {}
        extra, _notes = comparison_predictions(plan, problem, keep=sims)
        allp = {**extra, **preds}
        oc.peak_fjm_mN = _peak((allp.get("fjm") or {}).get("forces_mN"))
        oc.peak_tdcr_mN = _peak((allp.get("tdcr") or {}).get("forces_mN"))
        gif = out / "preview.gif" if args.animate else None
        make_preview(out / "plan.json", out / "preview.png", animate=gif, compare=extra,
                     plan=plan, problem=problem, sims=sims)
        oc.files["preview"] = str(out / "preview.png")
        if gif:
            oc.files["animation"] = str(gif)
        oc.times["preview_s"] = time.perf_counter() - t
        prog.stage(head, f"preview -> {final / 'preview.png'} ({oc.times['preview_s']:.1f} s)")

        scale = _parse_scale(args.time_scale)
        if scale is None:
            dur = oc.plan_duration_s or 60.0
            scale = min(1.0, args.target_s / max(dur, 1e-6))
        oc.time_scale = scale
        sensors = None
        mode = (plan.get("predicted") or {}).get("mode", args.mode) if isinstance(
            plan.get("predicted"), dict) else args.mode
        if problem.checkpoints:
            from .preview import simulate_prediction
            pred = simulate_prediction(plan, problem, mode,
                                       (plan_predictions(plan).get(mode) or {}).get("strategy"))
            sensors = PredictedSensors(pred, [c.name for c in problem.checkpoints],
                                       problem.robot.segment_length)
        t = time.perf_counter()
        prog.stage(head, f"execute on the emulator (time scale {scale:.4g}) ...")
        res, _n = execute_on_emulator(plan, problem, out / "journal.jsonl", time_scale=scale,
                                      sensors=sensors, progress=prog.exec_cb(head))
        oc.exec_s = time.perf_counter() - t
        oc.files["journal"] = str(out / "journal.jsonl")
        prog.stage(head, f"executed {res.total} commands ({res.status}) in {oc.exec_s:.1f} s")

        t = time.perf_counter()
        _man, measured, _n2 = make_report(out / "journal.jsonl", out / "report.png", plan=plan,
                                          problem=problem)
        oc.measured_peak_mN = _peak(measured)
        oc.files["report"] = str(out / "report.png")
        oc.times["report_s"] = time.perf_counter() - t
        _swap_in(stage, final)
        stage = None
        oc.files = {k: str(final / Path(v).name) for k, v in oc.files.items()}
        prog.stage(head, f"report -> {final / 'report.png'}")
    except JSnakeError as exc:
        oc.status, oc.error, oc.exit_code = "failed", exc.message, exc.exit_code
        if env_flag("JSNAKE_DEBUG"):
            raise
    except Exception as exc:  # noqa: BLE001 - one bad problem must not stop the others
        if env_flag("JSNAKE_DEBUG"):
            raise
        oc.status, oc.error, oc.exit_code = "failed", f"{type(exc).__name__}: {exc}", 1
    except BaseException:          # Ctrl-C: park this attempt's files, keep the old ones
        if stage is not None:
            _park_partial(stage, out_root / f"{oc.problem}.failed")
        raise
    if stage is not None:          # failed: keep the previous outputs, park the partial ones
        kept = _park_partial(stage, out_root / f"{oc.problem}.failed")
        if kept:
            oc.error = oc.error.replace(str(stage), str(kept))   # e.g. the --resume journal
            oc.error += f" (partial outputs of this attempt are in {kept}/; the previous " \
                        f"outputs in {out_root / oc.problem}/, if any, are untouched)"
    if oc.status != "ok":
        prog.stage(head, f"FAILED: {oc.error}")
    return oc


def _swap_in(stage: Path, final: Path) -> None:
    """Replace folder ``final`` by the complete folder ``stage`` (renames in one folder)."""
    old = final.with_name(f".{final.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(stage, final)
    shutil.rmtree(old, ignore_errors=True)


def _park_partial(stage: Path, failed: Path) -> Path | None:
    """Move a failed attempt's files to ``failed`` (replacing an older one); None if the
    attempt wrote nothing (then nothing is left behind)."""
    if not stage.exists():
        return None
    if not any(stage.iterdir()):
        stage.rmdir()
        return None
    shutil.rmtree(failed, ignore_errors=True)
    os.replace(stage, failed)
    return failed


def summary_table(outcomes: list[Outcome]) -> str:
    """The final summary as a Markdown table."""
    def f(v, fmt="{:.0f}"):
        return "–" if v is None else fmt.format(v)
    rows = ["| problem | status | cycles | on robot (min) | emulated (s) | time scale | "
            "ring peak FJM (mN) | ring peak, same plan tendon-only (mN) | "
            "measured ring peak (mN) |",
            "|---|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        rows.append(f"| {o.problem} | {o.status} | {f(o.cycles)} | "
                    f"{f(None if o.plan_duration_s is None else o.plan_duration_s / 60, '{:.1f}')}"
                    f" | {f(o.exec_s, '{:.1f}')} | {f(o.time_scale, '{:.3g}')} | "
                    f"{f(o.peak_fjm_mN)} | {f(o.peak_tdcr_mN)} | {f(o.measured_peak_mN)} |")
    return "\n".join(rows)


def run(args) -> int:
    from ..fileio import check_input_file, check_output_dir, sniff_kind
    _parse_scale(args.time_scale)
    if not (math.isfinite(args.target_s) and args.target_s > 0):
        raise BadInputError(f"--target-s {args.target_s:g}: expected a positive number of "
                            "seconds (execution wall time per problem; default 4).")
    paths = [Path(p) for p in args.problems] or bundled_problems()
    if not paths:
        raise BadInputError("no problem files given and none found under problems/; pass "
                            "problem files (e.g. problems/c_gentle.toml).")
    for p in paths:
        check_input_file(p, "problem file", text=False,
                         hint="Problem files are TOML, e.g. problems/c_gentle.toml.")
        if sniff_kind(p) == "plan":
            raise BadInputError(f"'{p}' is a plan file, not a problem: 'jsnake run' plans "
                                "problem files (.toml); to run an existing plan use "
                                f"'jsnake execute {p}' (and 'jsnake preview {p}').")
    out_root = check_output_dir(args.out_dir, "-o")
    prog = _Progress()
    outcomes = []
    for k, path in enumerate(paths, 1):
        head = f"[run {k}/{len(paths)} {path.stem}]"
        outcomes.append(run_problem(path, out_root, args, prog, head))
    if args.json:
        print(json.dumps([o.__dict__ for o in outcomes], indent=2))
    else:
        print(summary_table(outcomes))
        for o in outcomes:
            if o.status != "ok":
                print(f"\n{o.problem}: {o.error}")
        print(f"\noutputs in {out_root}/<problem>/ (plan.json, preview.png, journal.jsonl, "
              "report.png)")
    codes = {o.exit_code for o in outcomes}
    if codes <= {0}:
        return 0
    return 2 if codes <= {0, 2} else 1
