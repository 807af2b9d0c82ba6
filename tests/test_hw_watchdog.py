"""The emulated board's 500 ms host watchdog, measured over a real pty."""

from __future__ import annotations

import time

import pytest

from hw import protocol as P
from hw.commands import AxisTable, Home, Move
from hw.driver import Driver
from hw.emulator import Emulator


def test_host_silence_stops_motors_within_500ms_and_jams_every_fjm():
    table = AxisTable(vacuum_switch_s=0.05)
    with Emulator(time_scale=1.0, table=table) as emu:
        d = Driver(emu.path)
        d.open()
        d.begin_run(99, 1)
        for cid, cmd in ((1, Home()), (2, Move({"base": 30.0}, 3.0))):
            pkt = d.request(P.COMMAND, P.encode_command_body(cid, 0, cmd, d.table))
            assert pkt.type == P.ACK
        # wait until the base is moving, then fall silent
        t_end = time.monotonic() + 1.0
        while not emu.snapshot()["moving"] and time.monotonic() < t_end:
            d.request(P.HEARTBEAT)
            time.sleep(0.01)
        assert emu.snapshot()["moving"]
        t_last = d._last_tx
        t_prev = time.monotonic()
        while emu.snapshot()["moving"] and time.monotonic() < t_last + 2.0:
            t_prev = time.monotonic()
            time.sleep(0.001)
        t_stop = time.monotonic()
        poll_gap = t_stop - t_prev          # how finely this (loaded) machine let us look
        snap = emu.snapshot()
        time.sleep(0.1)
        later = emu.snapshot()
        d.close()
    # measured from the host's side (last byte written -> motion seen stopped) ...
    assert 0.45 <= t_stop - t_last <= 0.55 + poll_gap, (t_stop - t_last, poll_gap)
    # ... and as the board recorded it
    (trip,) = emu.watchdog_trips
    assert 0.45 <= trip["trip"] - trip["last_rx"] <= 0.55
    assert 0.45 <= trip["trip"] - t_last <= 0.55
    assert trip["was_moving"]
    # motors stopped mid-move, where 10 mm/s since the move's start puts them at the
    # trip, and stay stopped; every FJM jams (commanded at the trip)
    (start,) = [e["t"] for e in emu.log if e["cmd_id"] == 2 and e["event"] == "start"]
    assert snap["positions_mm"]["base"] == pytest.approx(10.0 * (trip["trip"] - start),
                                                         abs=0.01)
    assert 0 < snap["positions_mm"]["base"] < 30.0
    assert later["positions"] == snap["positions"]
    assert all(snap["target_jammed"].values())
    assert all(later["jammed"].values())
    assert later["fault"] == P.FAULT_CODES["watchdog"] and later["queue_len"] == 0
    released = [v for v in emu.vac_log if not v["jam"] and v["cause"] != "command"]
    assert released == []
