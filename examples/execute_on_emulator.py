"""Execute a plan's command schedule on the built-in board emulator.

Compiles the designed bends of ``problems/c_gentle.toml`` (one segment per FTL
cycle, FJM order ES1) into board commands (``planner.schedule.compile_schedule``),
starts the board emulator on a pseudo-terminal (100x faster than real time),
streams the schedule through the real host driver (``hw.driver.Driver``) with an
append-only journal, and prints what the board reports.

    uv run python examples/execute_on_emulator.py [OUTDIR]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from hw.driver import Driver
from hw.emulator import Emulator
from planner import kinematics
from planner.mechanics import strategy_order
from planner.problem import load_problem
from planner.schedule import Cycle, board_table, compile_schedule, schedule_duration

HERE = Path(__file__).resolve().parent


def main(out_dir: Path) -> int:
    problem = load_problem(HERE.parent / "problems" / "c_gentle.toml")
    bends, directions = kinematics.signed_to_bends(problem.reference_bends())
    cycles = [Cycle(segments=1, bend=float(b), direction=float(g),
                    fjm_order=strategy_order("ES1")) for b, g in zip(bends, directions,
                                                                     strict=True)]
    schedule = compile_schedule(problem, bends, directions, cycles)
    nominal = schedule_duration(schedule, problem.robot)
    print(f"{problem.name}: {len(cycles)} cycles -> {len(schedule)} commands, "
          f"{nominal / 60:.1f} min on the robot")
    out_dir.mkdir(parents=True, exist_ok=True)
    journal = out_dir / "c_gentle.journal.jsonl"
    journal.unlink(missing_ok=True)
    last = {"cycle": None}

    def progress(p):
        if p.cycle != last["cycle"]:
            last["cycle"] = p.cycle
            print(f"  cycle {p.cycle}: step {p.done}/{p.total}, ETA {p.eta_s:.1f} s")

    with Emulator(time_scale=0.01, table=board_table(problem.robot)) as emu:
        with Driver(emu.path) as drv:
            print(f"board: {drv.identity.describe()}")
            res = drv.execute(schedule, journal_path=str(journal), progress=progress,
                              home_first=True)
    print(f"{res.status}: {res.executed} of {res.total} commands in {res.elapsed_s:.1f} s "
          f"(resends {res.resends})")
    pos = {a: round(drv.table[a].to_mm(s), 3) for a, s in res.final_positions.items()}
    print(f"final axis positions (mm): {json.dumps(pos)}")
    print(f"journal: {journal} ({len(journal.read_text().splitlines())} records)")
    return 0


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="jsnake-"))
    sys.exit(main(out))
