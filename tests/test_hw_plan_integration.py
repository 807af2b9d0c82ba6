"""A planner-compiled schedule (planner.schedule.compile_schedule on the C-Gentle
channel's designed bends) executed on the emulated board with random faults."""

from __future__ import annotations

from pathlib import Path

from hw.driver import Driver
from hw.emulator import Emulator, FaultInjector

ROOT = Path(__file__).resolve().parent.parent


def test_compiled_c_gentle_schedule_survives_faults_exactly():
    from planner import kinematics
    from planner.mechanics import strategy_order
    from planner.problem import load_problem
    from planner.schedule import Cycle, board_table, compile_schedule

    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    bends, directions = kinematics.signed_to_bends(problem.reference_bends())
    cycles = [Cycle(segments=1, bend=float(b), direction=float(g),
                    fjm_order=strategy_order("ES1")) for b, g in zip(bends, directions,
                                                                     strict=True)]
    schedule = compile_schedule(problem, bends, directions, cycles)
    table = board_table(problem.robot)
    faults = FaultInjector(rates={"drop": 0.02, "corrupt": 0.02, "duplicate": 0.02,
                                  "reorder": 0.02, "busy": 0.02}, seed=21)
    with Emulator(time_scale=0.0, table=table, faults=faults) as emu:
        d = Driver(emu.path)
        d.open()
        res = d.execute(schedule)
        d.close()
        assert res.status == "completed" and res.total == len(schedule)
        assert emu.audit(schedule) == []
    assert sum(faults.counts.values()) >= 5
