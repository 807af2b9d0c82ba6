"""``jsnake execute PLAN``: stream a plan's schedule to the board (or the built-in emulator)."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from ..errors import BadInputError, ExecutionError, PlanFileError


def register(sub) -> None:
    p = sub.add_parser(
        "execute", help="execute a plan's schedule on the board or the built-in emulator",
        description="Execute the command schedule of PLAN (a plan JSON file whose 'schedule' "
                    "key holds the hw command list, or a bare JSON list of commands).  The "
                    "schedule is checked against the board's interlocks first.  Without "
                    "--port the built-in emulator is started in-process.  On any fault or "
                    "Ctrl-C the robot is put in its safe state (motors stopped, every FJM "
                    "jammed); with --journal the execution can be continued with --resume.")
    p.add_argument("plan", metavar="PLAN", help="plan JSON file (or a JSON list of commands)")
    p.add_argument("--port", metavar="PATH", default=None,
                   help="serial port of the board or of `jsnake emulate` (default: start the "
                        "built-in emulator)")
    p.add_argument("--journal", metavar="FILE", default=None,
                   help="append-only execution journal (JSONL, fsync'd); needed for --resume")
    p.add_argument("--resume", action="store_true",
                   help="continue the execution recorded in --journal (nothing is repeated "
                        "or skipped)")
    p.add_argument("--accept-reset", action="store_true",
                   help="if the board was reset, trust the positions it retained and continue "
                        "(otherwise a reset stops the execution: re-home and start again)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="built-in emulator only: multiply physical durations by X (default 1)")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="built-in emulator only: random fault rates (see `jsnake emulate`)")
    p.add_argument("--sensors", choices=("none", "twin"), default="none",
                   help="built-in emulator only: what its checkpoint force sensors read "
                        "(none: 0 mN; twin: the plan replayed first in the MuJoCo twin, "
                        "docs/twin.md -- needs the 'twin' extra and the plan's problem file)")
    p.add_argument("--window", type=int, default=8,
                   help="most unfinished commands on the board at once (default 8)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


def board_table_for_plan(path: str, data=None):
    """The emulated board's axis table for the robot a plan was compiled for
    (``planner.schedule.board_table`` of the plan's ``robot``), or the prototype's
    (``hw.commands.PROTOTYPE_AXES``) for a bare schedule or a plan without a robot.
    ``data``: the file's JSON if the caller already loaded it (``_load_json``)."""
    from hw.commands import PROTOTYPE_AXES

    data = _load_json(path) if data is None else data
    if not isinstance(data, dict) or not isinstance(data.get("robot"), dict):
        return PROTOTYPE_AXES
    from ..robot import RobotSpec
    from ..schedule import board_table
    return board_table(RobotSpec.from_mm_dict(data["robot"], file=path))


def _planner_interlocks(path: str, schedule, table, data=None) -> None:
    """For a plan with a ``robot``: ``planner.schedule.check_interlocks`` (the board's
    interlocks, per-cycle head-bend rule included, plus the planner's payout rule) on
    the board's own table, before anything moves.  Raises BadInputError (exit 2).
    ``data``: the file's JSON if the caller already loaded it."""
    data = _load_json(path) if data is None else data
    if not isinstance(data, dict) or not isinstance(data.get("robot"), dict):
        return
    from ..errors import InterlockError
    from ..robot import RobotSpec
    from ..schedule import check_interlocks
    spec = RobotSpec.from_mm_dict(data["robot"], file=path)
    try:
        check_interlocks(schedule, spec, table=table)
    except InterlockError as exc:
        raise BadInputError(f"plan file {path}: {exc.message}") from exc


_MAKE = ("A plan is the JSON that 'jsnake plan' writes (its 'schedule' key holds the "
         "command list), or a bare JSON list of commands.")


def _load_json(path: str):
    """The JSON of an execute input, checked.  A file that declares a plan ``format``
    and either carries a ``robot`` or a format other than ``planner.planfile.FORMAT``
    goes through the shared plan loader (``commands.preview.load_plan``: format,
    robot, path, schedule, NaN/inf); a bare command list, a ``{"schedule": [...]}``
    document or a robot+schedule document is refused if any number is NaN/inf.
    Raises PlanFileError (exit 2) naming the file and the field."""
    from ..fileio import check_input_file, non_finite_field
    from ..planfile import FORMAT
    from .preview import load_plan

    check_input_file(path, "plan file", hint=_MAKE, error=PlanFileError)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise PlanFileError(f"cannot read plan file {path}: {exc.strerror}.",
                            file=str(path)) from None
    except json.JSONDecodeError as exc:
        raise PlanFileError(f"plan file {path} is not valid JSON (line {exc.lineno}, column "
                            f"{exc.colno}: {exc.msg}).", file=str(path)) from None
    if isinstance(data, dict) and "format" in data and (
            "robot" in data or data.get("format") != FORMAT):
        return load_plan(path)
    bad = non_finite_field(data)
    if bad:
        raise PlanFileError(f"plan file {path}: field '{bad}' is NaN or infinite, expected a "
                            "finite number; the file was edited or damaged: re-run "
                            "'jsnake plan'.", file=str(path), field=bad)
    return data


def check_time_scale(value: float, flag: str = "--time-scale") -> float:
    """``value`` if it is a finite number >= 0, else BadInputError naming ``flag``."""
    if not math.isfinite(value) or value < 0:
        raise BadInputError(f"{flag} is {value:g}, expected a finite number >= 0 (1 real "
                            "time, 0.01 fast, 0 instant).", field=flag)
    return value


def read_schedule(path: str, data=None):
    """The schedule of a plan file (the 'schedule' key) or of a bare command list.
    ``data``: the file's JSON if the caller already loaded it (``_load_json``)."""
    from hw.commands import schedule_from_json
    from hw.errors import ScheduleError

    data = _load_json(path) if data is None else data
    try:
        return schedule_from_json(data)
    except ScheduleError as exc:
        raise PlanFileError(f"plan file {path}: {exc.message}", field=exc.field) from exc


class _ProgressPrinter:
    def __init__(self, stream=None):
        self.stream = stream = stream if stream is not None else sys.stderr
        self.tty = stream.isatty()
        self.last = 0.0

    def __call__(self, p) -> None:
        now = time.monotonic()
        final = p.done == p.total
        if not final and now - self.last < (0.1 if self.tty else 2.0):
            return
        self.last = now
        eta = f"{int(p.eta_s // 60)}:{int(p.eta_s % 60):02d}"
        cyc = f"cycle {p.cycle}" if p.cycle is not None else ""
        line = f"[{p.done:>5}/{p.total}] {cyc:<9} ETA {eta:>6}  {p.description[:60]}"
        if self.tty:
            self.stream.write("\r" + line.ljust(100) + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _twin_sensors(path: str, data):
    """Emulator sensor model fed by a MuJoCo replay of the plan at ``path``
    (:func:`planner.twin.emulator_sensor_model`; the twin's owner's addition)."""
    from ..twin import emulator_sensor_model
    from .simulate import _load_input
    problem, bends, dirs, cycles, _kind = _load_input(path)
    mode = None
    if isinstance(data, dict):
        mode = data.get("mode") or (data.get("predicted") or {}).get("mode")
    print("jsnake execute: replaying the plan in the MuJoCo twin for the sensor readings",
          file=sys.stderr)
    return emulator_sensor_model(problem, bends, dirs, cycles,
                                 mode=mode if mode in ("fjm", "tdcr") else "fjm",
                                 strategy=None)


def run(args) -> int:
    from hw.driver import Driver
    from hw.emulator import Emulator
    from hw.errors import HwError, InterlockViolation

    data = _load_json(args.plan)       # read and checked once for all uses below
    schedule = read_schedule(args.plan, data)
    if args.resume and not args.journal:
        raise BadInputError("--resume needs --journal FILE (the journal of the execution to "
                            "continue).")
    if args.port is None and args.resume:
        raise BadInputError("--resume needs --port: a freshly started built-in emulator has "
                            "none of the previous execution's state.")
    if args.window < 1:
        raise BadInputError(f"--window is {args.window}, expected >= 1.")
    check_time_scale(args.time_scale)
    if args.journal:
        from ..fileio import check_output_file
        if Path(args.journal).is_dir():
            raise BadInputError(f"--journal {args.journal}: is a folder, not a journal file; "
                                "give a file name inside it, e.g. --journal "
                                f"{Path(args.journal) / 'execute.jsonl'}.", field="--journal")
        if not args.resume:
            check_output_file(args.journal, "--journal", what="journal")
    sensor_kw = {}
    if getattr(args, "sensors", "none") == "twin":
        if args.port is not None:
            raise BadInputError("--sensors twin only applies to the built-in emulator (without "
                                "--port); `jsnake emulate` has its own sensors.",
                                field="--sensors")
        sensor_kw["sensor_model"] = _twin_sensors(args.plan, data)
    emu = None
    try:
        if args.port is None:
            emu = Emulator(time_scale=args.time_scale, faults=args.faults,
                           table=board_table_for_plan(args.plan, data), **sensor_kw)
            port = emu.start()
            print(f"jsnake execute: built-in emulator on {port} (time scale "
                  f"{args.time_scale:g})", file=sys.stderr)
        else:
            if args.faults:
                raise BadInputError("--faults only applies to the built-in emulator (without "
                                    "--port); for `jsnake emulate` pass it there.")
            port = args.port
        drv = Driver(port, window=args.window)
        ident = drv.open()
        print(f"jsnake execute: {ident.describe()}", file=sys.stderr)
        printer = None if args.quiet else _ProgressPrinter()
        try:
            # nothing has moved yet: a refused plan leaves the board as it was
            _planner_interlocks(args.plan, schedule, drv.table, data)
            res = drv.execute(schedule, journal_path=args.journal, resume=args.resume,
                              accept_reset=args.accept_reset,
                              progress=printer)
        finally:
            drv.close()
    except InterlockViolation as exc:
        hint = ("" if emu is not None else
                "  If the board is `jsnake emulate`, start it with `--plan PLAN` so that its "
                "axis table matches the robot the plan was compiled for.")
        raise BadInputError(exc.message + hint) from exc
    except HwError as exc:
        if exc.exit_code == 2:
            raise BadInputError(exc.message) from exc
        raise ExecutionError(exc.message) from exc
    finally:
        if emu is not None:
            emu.stop()
    pos = ", ".join(f"{a} {v:.3f}" for a, v in
                    ((a, drv.table[a].to_mm(s)) for a, s in res.final_positions.items()))
    print(f"executed {res.executed} of {res.total} steps ({res.skipped_done} already done) in "
          f"{res.elapsed_s:.2f} s; resends {res.resends}, resyncs {res.resyncs}; final "
          f"positions (mm): {pos}")
    return 0
