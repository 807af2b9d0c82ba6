"""``jsnake emulate``: run the board emulator on a pseudo-terminal and print its port."""

from __future__ import annotations

import sys

from ..errors import BadInputError


def register(sub) -> None:
    p = sub.add_parser(
        "emulate", help="run the board emulator on a pseudo-terminal and print its port",
        description="Run the JammingSnake board emulator (protocol v1, docs/protocol.md) on a "
                    "real pseudo-terminal until Ctrl-C.  It prints the port path on stdout; "
                    "pass it to `jsnake execute --port`.  Faults can be injected at run time "
                    "by writing a spec line to PORT.ctl, e.g. `echo reset > PORT.ctl`.")
    p.add_argument("--port", metavar="PATH", default=None,
                   help="symlink path to publish the pty under (default /tmp/jsnake-board-PID)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="multiply every physical duration (moves, dwells, ~2 s vacuum "
                        "switching) by X: 1 real time (default), 0.01 fast, 0 instant")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="random fault rates, e.g. 'drop=0.01,corrupt=0.01,seed=3' or "
                        "'mix=0.01' (kinds: drop corrupt duplicate reorder delay noise busy "
                        "reset disconnect)")
    p.add_argument("--seed", type=int, default=0, help="seed for boot ids (default 0)")
    p.add_argument("--plan", metavar="PLAN", default=None,
                   help="take the board's axis table from the robot of this plan file "
                        "(default: the prototype's table, hw.commands.PROTOTYPE_AXES)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hw.commands import PROTOTYPE_AXES
    from hw.emulator import Emulator, run_forever
    from hw.errors import HwError

    from .execute import board_table_for_plan, check_time_scale

    check_time_scale(args.time_scale)
    table = board_table_for_plan(args.plan) if args.plan else PROTOTYPE_AXES
    try:
        emu = Emulator(args.port, time_scale=args.time_scale, faults=args.faults,
                       seed=args.seed, control_fifo=True, table=table)
        print(f"jsnake emulate: board emulator (time scale {args.time_scale:g}) on the port "
              "below; Ctrl-C to stop.", file=sys.stderr, flush=True)
        run_forever(emu)
    except HwError as exc:
        raise BadInputError(exc.message) from exc
    except OSError as exc:
        raise BadInputError(f"cannot start the emulator on {args.port or '/tmp'}: "
                            f"{exc.strerror}.") from exc
    return 0
