"""The emulated board's state machine, message by message over a real pty
(the rules of docs/protocol.md section 4)."""

from __future__ import annotations

import struct
import time

import pytest

from hw import protocol as P
from hw.commands import AxisTable, FjmExtend, Home, Jam, Move, Release
from hw.driver import Driver
from hw.emulator import Emulator


@pytest.fixture()
def board():
    with Emulator(time_scale=1.0, table=AxisTable(vacuum_switch_s=0.02)) as emu:
        d = Driver(emu.path)
        d.open()
        yield emu, d
        d.close()


def _cmd(d, cid, cmd, tag=0):
    pkt = d.request(P.COMMAND, P.encode_command_body(cid, tag, cmd, d.table))
    if pkt.type == P.ACK:
        return ("ack", P.decode_ack(pkt.body)[1])
    if pkt.type == P.NAK:
        _, reason, _, expected, _ = P.decode_nak(pkt.body)
        return ("nak", reason, expected)
    return ("busy",)


def _wait(emu, pred, timeout=2.0):
    t_end = time.monotonic() + timeout
    while not pred(emu.snapshot()):
        assert time.monotonic() < t_end
        time.sleep(0.002)


def test_command_acceptance_rules(board):
    emu, d = board
    assert _cmd(d, 1, Home()) == ("nak", "no_run", 1)
    d.begin_run(7, 1)
    assert _cmd(d, 2, Home()) == ("nak", "gap", 1)
    assert _cmd(d, 1, Home()) == ("ack", P.ACK_OK)
    assert _cmd(d, 1, Home()) == ("ack", P.ACK_DUPLICATE)          # never queued twice
    assert _cmd(d, 2, Jam(1)) == ("ack", P.ACK_OK)
    assert _cmd(d, 3, FjmExtend(1, 5.0)) == ("nak", "jammed", 3)   # against the planned state
    assert _cmd(d, 3, Move({"base": 5.0}, 0.1)) == ("nak", "speed", 3)
    assert _cmd(d, 3, Release(1)) == ("ack", P.ACK_OK)
    _wait(emu, lambda s: s["last_done_id"] == 3)
    assert [e["cmd_id"] for e in emu.executed()] == [1, 2, 3]
    # malformed body and unknown message type
    pkt = d.request(P.COMMAND, struct.pack("<IIB", 4, 0, P.OP_JAM))
    assert P.decode_nak(pkt.body)[1] == "malformed"
    pkt = d.request(0x7E, b"")
    assert pkt.type == P.NAK and P.decode_nak(pkt.body)[1] == "unknown"
    # BEGIN_RUN: same run id is a no-op, a new one is refused while busy
    d.begin_run(7, 1)
    assert emu.snapshot()["next_id"] == 4
    assert _cmd(d, 4, Move({"base": 10.0}, 1.0)) == ("ack", P.ACK_OK)
    pkt = d.request(P.BEGIN_RUN, P.encode_begin_run(8, 1))
    assert pkt.type == P.NAK and P.decode_nak(pkt.body)[1] == "state"


def test_stop_estop_clear_fault(board):
    emu, d = board
    d.begin_run(1, 1)
    _cmd(d, 1, Home())
    _cmd(d, 2, Move({"base": 20.0}, 2.0))
    _cmd(d, 3, Move({"base": 0.0}, 2.0))
    _wait(emu, lambda s: s["moving"])
    d.request(P.STOP)
    s = emu.snapshot()
    assert s["executing"] is None and s["queue_len"] == 0 and s["fault"] == 0
    assert not any(s["target_jammed"].values())           # STOP leaves the vacuum alone
    assert s["next_id"] == s["last_done_id"] + 1 == 2     # the aborted ids may be resent
    assert 0 < s["positions_mm"]["base"] < 20.0
    assert _cmd(d, 2, Move({"base": 20.0}, 2.0)) == ("ack", P.ACK_OK)
    d.request(P.ESTOP)
    s = emu.snapshot()
    assert s["fault"] == P.FAULT_CODES["estop"] and all(s["target_jammed"].values())
    assert _cmd(d, 2, Jam(1)) == ("nak", "fault", 2)
    d.clear_fault()
    assert _cmd(d, 2, Jam(1)) == ("ack", P.ACK_OK)


def test_reset_retains_positions_until_accepted(board):
    emu, d = board
    d.begin_run(5, 1)
    _cmd(d, 1, Home())
    _cmd(d, 2, Move({"base": 30.0}, 3.0))
    _wait(emu, lambda s: s["moving"])
    emu.faults.inject("reset", when="now")
    _wait(emu, lambda s: not s["homed"])
    before = emu.snapshot()
    ident = d.identify()
    assert ident.boot_id == before["boot_id"] != emu.resets[0]["old_boot_id"]
    st = d.status()
    assert st.retained and not st.homed and st.run_id == 5 and st.last_done_id == 1
    assert 0 < st.positions_by_axis()["base"] < 6000
    assert st.target_jammed_mask == 0x0F                  # every FJM jams at boot
    assert _cmd(d, 2, Move({"base": 30.0}, 3.0)) == ("nak", "not_homed", 2)
    d.accept_positions()
    assert _cmd(d, 2, Release(1)) == ("ack", P.ACK_OK)


def test_sensors_and_identify(board):
    emu, d = board
    emu.sensor_model = lambda st, t: {"middle": 12.345}
    assert d.sensors() == {"middle": 12.345}
    ident = d.identify()
    assert ident.protocol_version == 1 and ident.queue_depth == 16
    assert ident.watchdog_ms == 500 and ident.table.vacuum_switch_s == 0.02
