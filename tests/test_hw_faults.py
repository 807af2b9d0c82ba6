"""Every injected fault over a real pty: each step executes exactly once, final
positions are exact, no FJM is released unless the schedule commanded it."""

from __future__ import annotations

import time

import pytest

from hw.commands import PROTOTYPE_AXES, AxisTable, Move, check_schedule, example_ftl_schedule
from hw.driver import Driver
from hw.emulator import Emulator, FaultInjector
from hw.errors import BoardRejectedError, BoardResetError

SCHED = example_ftl_schedule(3)
FAST_VAC = AxisTable(vacuum_switch_s=0.02)   # moves still take time at time_scale > 0


def _at_step(n, fn):
    """A progress callback that calls ``fn()`` once, when step ``n`` completes."""
    def cb(p):
        if p.done == n:
            fn()
    return cb


def _execute(emu, sched=SCHED, **kw):
    d = Driver(emu.path)
    d.open()
    try:
        return d.execute(sched, **kw)
    finally:
        d.close()


@pytest.mark.parametrize("kind", ["drop", "corrupt", "duplicate", "reorder", "delay", "noise"])
def test_frame_fault(kind):
    faults = FaultInjector(rates={kind: 0.08}, seed=7, delay_s=0.04)
    with Emulator(time_scale=0.0, faults=faults) as emu:
        res = _execute(emu)
        assert res.status == "completed"
        assert emu.audit(SCHED) == []
    assert faults.counts[f"rx_{kind}"] + faults.counts[f"tx_{kind}"] >= 3, faults.counts


def test_busy_bursts():
    faults = FaultInjector(seed=1)
    with Emulator(time_scale=0.0, faults=faults) as emu:
        for _ in range(6):
            faults.inject("busy", burst=5)
        res = _execute(emu)
        assert emu.audit(SCHED) == []
    assert faults.counts["busy"] == 6
    assert res.diagnostics["busy"] >= 30


def test_short_disconnect_below_watchdog():
    faults = FaultInjector(seed=2)
    with Emulator(time_scale=0.0, faults=faults) as emu:
        res = _execute(emu, progress=_at_step(
            20, lambda: faults.inject("disconnect", seconds=0.25)))
        assert emu.audit(SCHED) == []
        assert emu.watchdog_trips == []
    assert faults.counts["disconnect"] == 1 and res.resends >= 1


def test_long_disconnect_trips_watchdog_then_recovers():
    faults = FaultInjector(seed=3)
    with Emulator(time_scale=0.02, table=FAST_VAC, faults=faults) as emu:
        res = _execute(emu, progress=_at_step(
            20, lambda: faults.inject("disconnect", seconds=0.8)))
        assert len(emu.watchdog_trips) == 1
        assert res.resyncs >= 1
        assert emu.audit(SCHED) == []


def test_reset_mid_move_with_accept_reset():
    faults = FaultInjector(seed=4)
    with Emulator(time_scale=0.02, table=FAST_VAC, faults=faults) as emu:
        faults.inject("reset", count=2, when="move")
        boot0 = emu.snapshot()["boot_id"]
        res = _execute(emu, accept_reset=True)
        assert len(emu.resets) == 2
        assert res.boot_id != boot0
        # the interrupted moves were aborted mid-way and completed once after the reset
        aborted = [e for e in emu.log if e["event"] == "aborted"]
        assert len(aborted) == 2
        assert emu.audit(SCHED) == []


def test_reset_without_accept_stops_safely():
    faults = FaultInjector(seed=5)
    with Emulator(time_scale=0.02, table=FAST_VAC, faults=faults) as emu:
        faults.inject("reset", when="move")
        with pytest.raises(BoardResetError, match="--accept-reset"):
            _execute(emu)
        time.sleep(0.05)
        snap = emu.snapshot()
        assert snap["executing"] is None and not snap["moving"]
        assert all(snap["target_jammed"].values())
        assert not snap["homed"]


def test_refused_command_puts_robot_in_safe_state():
    # a board with a shorter base travel than the host's pre-check knows refuses step 8
    table = AxisTable(axes=tuple(
        a if a.name != "base" else type(a)("base", 0.0, 20.0, 10.0, 200.0)
        for a in PROTOTYPE_AXES.axes))
    sched = SCHED[:8] + [Move({"base": 25.0, "fjm1": 125.0, "fjm2": 125.0, "fjm3": 125.0,
                               "fjm4": 125.0}, 3.0, cycle=1)]
    check_schedule(sched)      # fine for the prototype table
    with Emulator(time_scale=0.0, table=table) as emu:
        d = Driver(emu.path)
        d.open()
        d.table = PROTOTYPE_AXES        # pretend the host trusts a wrong table
        d.identity.table = PROTOTYPE_AXES
        with pytest.raises(BoardRejectedError) as ei:
            d.execute(sched)
        d.close()
        assert ei.value.reason == "range" and ei.value.index == 8
        snap = emu.snapshot()
        assert all(snap["target_jammed"].values()) and snap["executing"] is None
        assert snap["fault"] == 2           # e-stop latched


def test_sensor_readings_are_journalled(tmp_path):
    from hw.journal import read_records

    def model(board, t):
        # a ring at base = 30 mm: force grows with how far the base is past it
        return {"bottom": max(0.0, board["positions_mm"]["base"] - 30.0) * 10.0, "top": 0.0}

    journal = str(tmp_path / "j.jsonl")
    with Emulator(time_scale=0.02, table=FAST_VAC, sensor_model=model) as emu:
        d = Driver(emu.path)
        d.open()
        d.execute(SCHED, journal_path=journal, sensor_period_s=0.02)
        d.close()
        assert emu.audit(SCHED) == []
    recs = [r for r in read_records(journal) if r["type"] == "sensors"]
    assert len(recs) >= 10
    assert all(set(r["readings"]) == {"bottom", "top"} for r in recs)
    # base ends at 45 mm: the last readings are 150 mN (within the 1 uN wire resolution)
    assert recs[-1]["readings"]["bottom"] == 150.0


def test_sequence_numbers_wrap_during_streaming():
    faults = FaultInjector(rates={"drop": 0.03, "duplicate": 0.03}, seed=11)
    with Emulator(time_scale=0.0, faults=faults) as emu:
        d = Driver(emu.path)
        d.open()
        d._seq = 0xFFF0                      # host seq wraps after 15 packets
        with emu._lock:
            emu._tx_seq = 0xFFF8             # board seq wraps after 7 packets
        start = d._seq
        d.execute(SCHED)
        assert d._seq < start               # wrapped
        assert emu._tx_seq < 0xFFF8
        d.close()
        assert emu.audit(SCHED) == []


def test_link_lost_then_resume(tmp_path):
    from hw.errors import LinkLostError
    journal = str(tmp_path / "j.jsonl")
    faults = FaultInjector(seed=12)
    with Emulator(time_scale=0.02, table=FAST_VAC, faults=faults) as emu:
        d = Driver(emu.path, link_timeout_s=1.0)
        d.open()
        with pytest.raises(LinkLostError, match="--resume"):
            d.execute(SCHED, journal_path=journal, progress=_at_step(
                15, lambda: faults.inject("disconnect", seconds=2.0)))
        d.close()
        # the board's watchdog, not the host, made the robot safe
        assert len(emu.watchdog_trips) == 1
        snap = emu.snapshot()
        assert all(snap["target_jammed"].values()) and snap["executing"] is None
        time.sleep(1.1)                       # the cable is back
        d = Driver(emu.path)
        d.open()
        res = d.execute(SCHED, journal_path=journal, resume=True)
        d.close()
        assert res.skipped_done >= 15 and res.executed + res.skipped_done == len(SCHED)
        assert emu.audit(SCHED) == []


def test_board_that_stays_busy_is_reported_stuck():
    from hw.errors import HwError
    faults = FaultInjector(seed=13)
    with Emulator(time_scale=0.0, faults=faults) as emu:
        d = Driver(emu.path, stall_s=0.5)
        d.open()
        with pytest.raises(HwError, match="stuck"):
            d.execute(SCHED, progress=_at_step(
                10, lambda: faults.inject("busy", burst=10**6)))
        d.close()
        snap = emu.snapshot()
        assert all(snap["target_jammed"].values()) and snap["executing"] is None
        steps = [e["tag"] for e in emu.executed() if e["tag"] < len(SCHED)]
        assert len(steps) >= 10 and steps == list(range(len(steps)))
