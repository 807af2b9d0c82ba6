"""``jsnake``: the command-line interface.

Each subcommand lives in its own module ``planner.commands.<name>`` that
defines ``register(subparsers)``; it adds its parser and sets ``func`` to a
handler ``func(args) -> int``.  Exit codes: 0 ok, 2 bad input (a malformed
file, an infeasible problem, a dead port), 1 any other failure.  Errors print
one paragraph, never a traceback (set ``JSNAKE_DEBUG=1`` to get one).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import JSnakeError
from .settings import env_flag

#: Subcommands in the order ``jsnake --help`` lists them, with a one-line summary.
SUBCOMMANDS: dict[str, str] = {
    "run": "the whole job: plan, preview and execute (emulator) every given problem",
    "check": "validate a problem file and summarise it against the robot",
    "plan": "search, optimise and schedule a plan for a problem file",
    "simulate": "predict wall forces of an FTL execution (paper-style table)",
    "calibrate": "fit the mechanics model to the paper's force table",
    "preview": "plot a plan (channel, body, bends, forces) to an image",
    "emulate": "run the board emulator on a pseudo-terminal and print its port",
    "execute": "execute a plan's schedule on the board or the built-in emulator",
    "report": "plot force traces and the force table from an execution journal",
    "bench": "run benchmarks and write bench/*.md",
}


def _placeholder(sub, name: str, summary: str) -> None:
    p = sub.add_parser(name, help=f"{summary} (not built yet)",
                       description=f"{summary}.  This subcommand is not built yet.")
    p.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def run(_args) -> int:
        print(f"jsnake {name}: not built yet in this version.", file=sys.stderr)
        return 1

    p.set_defaults(func=run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jsnake",
        description="Motion planner for follow-the-leader continuum robots with "
                    "fibre-jamming variable stiffness (JammingSnake).",
    )
    parser.add_argument("--version", action="version", version=f"jsnake {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, summary in SUBCOMMANDS.items():
        modname = f"{__package__}.commands.{name}"
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            _placeholder(sub, name, summary)
            continue
        mod.register(sub)
    return parser


def _subparser(parser: argparse.ArgumentParser, name: str | None):
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        if name in getattr(action, "choices", {}):
            return action.choices[name]
    return None


def main(argv: list[str] | None = None) -> int:
    """Run ``jsnake``; returns the exit code (0 ok, 2 bad input, 1 failure).

    Every error ends as one ``jsnake CMD: error: ...`` paragraph on stderr: a
    :class:`JSnakeError`'s message, an ``OSError`` on a named file (exit 2: the path is
    the user's), and, as a last resort, any other exception (exit 1, with how to get
    the traceback).  ``JSNAKE_DEBUG=1`` re-raises instead.
    """
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # name the subcommand whose flags were wrong, not the top-level usage
        sub = _subparser(parser, getattr(args, "command", None)) or parser
        sub.error(f"unrecognized arguments: {' '.join(extra)} (see 'jsnake "
                  f"{(args.command + ' ') if getattr(args, 'command', None) else ''}--help')")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug = env_flag("JSNAKE_DEBUG")
    head = f"jsnake {args.command}: error:"
    try:
        return int(args.func(args) or 0)
    except JSnakeError as exc:
        if debug:
            raise
        print(f"{head} {exc.message}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"jsnake {args.command}: interrupted (Ctrl-C).", file=sys.stderr)
        return 1
    except OSError as exc:
        if debug:
            raise
        name = exc.filename2 or exc.filename   # os.replace(tmp, dst): dst is the user's
        if name is None:
            print(f"{head} {exc.strerror or exc} (an operating-system error; rerun with "
                  "JSNAKE_DEBUG=1 for the traceback).", file=sys.stderr)
            return 1
        print(f"{head} cannot use '{name}': {exc.strerror or exc}. Check that the "
              "path exists, is of the right kind (file or folder) and is writable, or "
              "choose another path.", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the last resort: one paragraph, no traceback
        if debug:
            raise
        print(f"{head} internal error {type(exc).__name__}: {exc}. This is a bug in "
              f"jsnake; rerun with JSNAKE_DEBUG=1 to see the traceback and report it.",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
