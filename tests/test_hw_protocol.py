"""hw.protocol: CRC-16/CCITT-FALSE, COBS, packets, sequence numbers, message bodies."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from hw import protocol as P
from hw.commands import PROTOTYPE_AXES, Dwell, FjmExtend, Home, Jam, Move, Release, TendonPull


def test_crc16_ccitt_false_check_value():
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


def test_cobs_known_vectors():
    # vectors from the COBS paper / Wikipedia
    assert P.cobs_encode(b"\x00") == b"\x01\x01"
    assert P.cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert P.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert P.cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"
    assert P.cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255)) + b"\x01"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_roundtrip_and_no_zero(data):
    enc = P.cobs_encode(data)
    assert b"\x00" not in enc
    assert P.cobs_decode(enc) == data


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 255), st.integers(0, 0xFFFF), st.binary(max_size=200),
       st.integers(0, 10_000), st.integers(0, 7))
def test_any_single_bit_flip_is_detected(ptype, seq, body, pos, bit):
    frame = P.encode_packet(ptype, seq, body)
    assert P.decode_frame(frame[:-1]) == P.Packet(ptype, seq, body)
    b = bytearray(frame[:-1])
    i = pos % len(b)
    b[i] ^= 1 << bit
    if b[i] == 0:     # a flipped-to-zero byte splits the frame: both halves are rejected
        return
    assert P.decode_frame(bytes(b)) is None


def test_decoder_resynchronises_after_garbage():
    f1 = P.encode_packet(P.ACK, 1, b"abc")
    f2 = P.encode_packet(P.STATUS, 2, b"\x00\x01")
    dec = P.FrameDecoder()
    pkts = dec.feed(b"\x13\x37garbage\x00" + f1[:5]) + dec.feed(f1[5:] + b"\xff" * 400 + b"\x00"
                                                                + f2)
    assert [p.seq for p in pkts] == [1, 2]
    assert dec.bad_frames == 2


def test_seq_wraparound():
    assert P.seq_after(1, 0xFFFF)
    assert P.seq_after(0, 0xFFFF)
    assert not P.seq_after(0xFFFF, 0)
    assert P.seq_after(0x7FFF, 0)
    assert not P.seq_after(0x8000, 0)


def test_command_bodies_roundtrip_in_steps():
    t = PROTOTYPE_AXES
    for c in [Jam(1), Release(4), Dwell(0.25), Home(),
              Move({"base": 12.345, "fjm3": 100.0}, 1.5), TendonPull(2, -0.7525),
              FjmExtend(1, 33.33)]:
        cid, tag, back = P.decode_command_body(P.encode_command_body(77, 5, c, t), t)
        assert (cid, tag) == (77, 5)
        assert type(back) is type(c)
        if isinstance(c, Move):
            assert back.axes == {a: t[a].to_mm(t[a].to_steps(v)) for a, v in c.axes.items()}
            assert back.duration_s == c.duration_s
    # a duration is rounded UP to whole microseconds (never faster than asked)
    body = P.encode_command_body(1, 0, Move({"base": 1.0}, 1e-7), t)
    assert struct.unpack_from("<I", body, 9)[0] == 1


def test_identify_and_status_roundtrip():
    ident = P.Identity(1, (1, 2, 3), 0xCAFEBABE, 16, 500, 0.5, PROTOTYPE_AXES)
    seq, back = P.decode_identify(P.encode_identify(42, ident))
    assert seq == 42 and back.boot_id == 0xCAFEBABE and back.queue_depth == 16
    assert back.table.axes == PROTOTYPE_AXES.axes
    assert abs(back.table.cap_radius_mm - PROTOTYPE_AXES.cap_radius_mm) < 1e-3
    s = P.Status(9, 1, 2, 3, 1, 5, 6, 7, 8, 9, 0x0F, 0x0E, tuple(range(-4, 5)), 1234)
    assert P.decode_status(P.encode_status(s)) == s
