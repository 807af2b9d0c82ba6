"""The host <-> board wire protocol (version 1): framing, CRC, messages.

Byte-exact specification: ``docs/protocol.md``.  In short:

* A *packet* is ``type u8 | flags u8 | seq u16 | body | crc u16``, every
  multi-byte integer little-endian.  ``crc`` is CRC-16/CCITT-FALSE (poly
  0x1021, init 0xFFFF, no reflection, xorout 0; "123456789" -> 0x29B1) over
  every byte before it.
* A *frame* on the wire is ``COBS(packet) 0x00``: consistent-overhead byte
  stuffing removes every 0x00 from the packet, so 0x00 only ever delimits
  frames.  A frame that fails COBS decoding, is too short or fails the CRC is
  silently dropped (the sender's timeout recovers).
* ``seq`` is a 16-bit per-sender counter that wraps (RFC 1982 serial-number
  arithmetic, :func:`seq_after`); replies carry the request's seq in
  ``ack_seq``.  Commands additionally carry a 32-bit ``cmd_id``: the board
  accepts ids strictly in order, so a resent or duplicated command is
  acknowledged again but never executed twice.

This module imports only the standard library (and :mod:`hw.commands`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from .commands import (
    AXES,
    AxisSpec,
    AxisTable,
    Command,
    Dwell,
    FjmExtend,
    Home,
    Jam,
    Move,
    Release,
    TendonPull,
)
from .errors import ProtocolError

PROTOCOL_VERSION = 1
MAX_PACKET = 250          # bytes before COBS (so a frame is at most 253 bytes)
AUTO_DURATION = 0xFFFFFFFF  # MOVE duration_us meaning "as fast as the speed limits allow"
NO_TAG = 0xFFFFFFFF       # COMMAND tag of host-internal commands (not schedule steps)

# ---- message types -------------------------------------------------------
# host -> board
IDENTIFY_REQ = 0x01
STATUS_REQ = 0x02
HEARTBEAT = 0x03
BEGIN_RUN = 0x04
SENSORS_REQ = 0x05
COMMAND = 0x10
STOP = 0x20
ESTOP = 0x21
CLEAR_FAULT = 0x22
ACCEPT_POSITIONS = 0x23
# board -> host
ACK = 0x80
NAK = 0x81
BUSY = 0x82
IDENTIFY = 0x83
STATUS = 0x84
SENSORS = 0x85
DONE = 0x86

TYPE_NAMES = {
    IDENTIFY_REQ: "IDENTIFY_REQ", STATUS_REQ: "STATUS_REQ", HEARTBEAT: "HEARTBEAT",
    BEGIN_RUN: "BEGIN_RUN", SENSORS_REQ: "SENSORS_REQ", COMMAND: "COMMAND", STOP: "STOP",
    ESTOP: "ESTOP", CLEAR_FAULT: "CLEAR_FAULT", ACCEPT_POSITIONS: "ACCEPT_POSITIONS",
    ACK: "ACK", NAK: "NAK", BUSY: "BUSY", IDENTIFY: "IDENTIFY", STATUS: "STATUS",
    SENSORS: "SENSORS", DONE: "DONE",
}

# ---- command opcodes -----------------------------------------------------
OP_JAM, OP_RELEASE, OP_MOVE, OP_DWELL, OP_HOME = 1, 2, 3, 4, 5

# ---- ACK codes, NAK reasons, states, flags -------------------------------
ACK_OK, ACK_DUPLICATE = 0, 1
NAK_REASONS = {1: "malformed", 2: "unknown", 3: "not_homed", 4: "range", 5: "speed",
               6: "jammed", 7: "bend", 8: "fault", 9: "no_run", 10: "gap", 11: "state"}
NAK_CODES = {v: k for k, v in NAK_REASONS.items()}
STATE_IDLE, STATE_RUNNING, STATE_FAULT = 0, 1, 2
STATE_NAMES = {0: "idle", 1: "running", 2: "fault"}
FLAG_HOMED, FLAG_RETAINED, FLAG_SWITCHING = 0x01, 0x02, 0x04
FAULT_NAMES = {0: "none", 1: "watchdog", 2: "estop", 3: "interlock", 4: "reset"}
FAULT_CODES = {v: k for k, v in FAULT_NAMES.items()}
DONE_COMPLETED, DONE_ABORTED = 0, 1
AXIS_ID = {a: i for i, a in enumerate(AXES)}


# --------------------------------------------------------------------------
# CRC-16/CCITT-FALSE and COBS
# --------------------------------------------------------------------------
def _crc_table() -> list[int]:
    tab = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        tab.append(c & 0xFFFF)
    return tab


_CRC_TABLE = _crc_table()


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection,
    xorout 0): ``crc16(b"123456789") == 0x29B1``."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing: the output contains no 0x00 byte."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises ValueError on a malformed input."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise ValueError("bad COBS block")
        out += data[i + 1:end]
        i = end
        if code < 255 and i < n:
            out.append(0)
    return bytes(out)


def seq_after(a: int, b: int) -> bool:
    """True if 16-bit sequence number ``a`` is newer than ``b`` (RFC 1982)."""
    d = (a - b) & 0xFFFF
    return 0 < d < 0x8000


# --------------------------------------------------------------------------
# Packets
# --------------------------------------------------------------------------
@dataclass
class Packet:
    """One decoded packet: message ``type``, ``flags``, ``seq`` and raw ``body``."""

    type: int
    seq: int
    body: bytes = b""
    flags: int = 0

    @property
    def name(self) -> str:
        return TYPE_NAMES.get(self.type, f"0x{self.type:02x}")


def encode_packet(ptype: int, seq: int, body: bytes = b"", flags: int = 0) -> bytes:
    """A complete wire frame: COBS(type flags seq body crc) + 0x00."""
    raw = struct.pack("<BBH", ptype, flags, seq & 0xFFFF) + body
    if len(raw) + 2 > MAX_PACKET:
        raise ValueError(f"packet of {len(raw) + 2} bytes exceeds {MAX_PACKET}")
    raw += struct.pack("<H", crc16(raw))
    return cobs_encode(raw) + b"\x00"


def decode_frame(frame: bytes) -> Packet | None:
    """Decode one frame (without its 0x00 delimiter); None if it is corrupt."""
    try:
        raw = cobs_decode(frame)
    except ValueError:
        return None
    if len(raw) < 6 or len(raw) > MAX_PACKET:
        return None
    if crc16(raw[:-2]) != struct.unpack_from("<H", raw, len(raw) - 2)[0]:
        return None
    ptype, flags, seq = struct.unpack_from("<BBH", raw, 0)
    return Packet(ptype, seq, bytes(raw[4:-2]), flags)


class FrameDecoder:
    """Incremental decoder: feed bytes, get complete valid packets.

    ``bad_frames`` counts frames dropped for COBS/CRC/length errors; frames
    longer than the maximum are discarded up to the next delimiter.
    """

    def __init__(self):
        self._buf = bytearray()
        self._overflow = False
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Packet]:
        out = []
        for chunk in _split_keep(data):
            if chunk == b"\x00":
                if self._overflow:
                    self.bad_frames += 1
                elif self._buf:
                    p = decode_frame(bytes(self._buf))
                    if p is None:
                        self.bad_frames += 1
                    else:
                        out.append(p)
                self._buf.clear()
                self._overflow = False
            else:
                if not self._overflow:
                    self._buf += chunk
                    if len(self._buf) > MAX_PACKET + 4:
                        self._overflow = True
                        self._buf.clear()
        return out


def _split_keep(data: bytes):
    start = 0
    while True:
        i = data.find(b"\x00", start)
        if i < 0:
            if start < len(data):
                yield data[start:]
            return
        if i > start:
            yield data[start:i]
        yield b"\x00"
        start = i + 1


# --------------------------------------------------------------------------
# Bodies
# --------------------------------------------------------------------------
def encode_command_body(cmd_id: int, tag: int, cmd: Command, table: AxisTable) -> bytes:
    """COMMAND body: cmd_id u32, tag u32, opcode u8, params (docs/protocol.md).

    Lengths are converted to integer micro-steps with ``table``; durations to
    whole microseconds, rounded up (a move is never faster than asked).
    """
    head = struct.pack("<II", cmd_id, tag)
    if isinstance(cmd, Jam):
        return head + struct.pack("<BB", OP_JAM, cmd.fjm)
    if isinstance(cmd, Release):
        return head + struct.pack("<BB", OP_RELEASE, cmd.fjm)
    if isinstance(cmd, Dwell):
        return head + struct.pack("<BI", OP_DWELL, _us(cmd.seconds))
    if isinstance(cmd, Home):
        return head + struct.pack("<B", OP_HOME)
    if isinstance(cmd, Move):
        axes, dur = cmd.axes, _us(cmd.duration_s)
    elif isinstance(cmd, (TendonPull, FjmExtend)):
        axes = {cmd.axis: cmd.length_mm}
        dur = AUTO_DURATION if cmd.duration_s is None else _us(cmd.duration_s)
    else:
        raise ValueError(f"cannot encode {cmd!r}")
    names = [a for a in AXES if a in axes]
    body = head + struct.pack("<BIB", OP_MOVE, dur, len(names))
    for a in names:
        body += struct.pack("<Bi", AXIS_ID[a], table[a].to_steps(axes[a]))
    return body


def _us(seconds: float) -> int:
    return min(AUTO_DURATION - 1, int(math.ceil(seconds * 1e6 - 1e-6)))


def decode_command_body(body: bytes, table: AxisTable) -> tuple[int, int, Command]:
    """Inverse of :func:`encode_command_body` -> (cmd_id, tag, command); raises
    ProtocolError('malformed'/'unknown').  MOVE always decodes to :class:`Move`
    (``duration_s`` None for AUTO is represented as a ``TendonPull``/``FjmExtend``
    when it has one tendon/FJM axis, else as a Move with the auto flag)."""
    try:
        cmd_id, tag, op = struct.unpack_from("<IIB", body, 0)
        p = 9
        if op in (OP_JAM, OP_RELEASE):
            (k,) = struct.unpack_from("<B", body, p)
            if not 1 <= k <= 4 or len(body) != p + 1:
                raise ProtocolError("malformed")
            return cmd_id, tag, (Jam(k) if op == OP_JAM else Release(k))
        if op == OP_DWELL:
            (us,) = struct.unpack_from("<I", body, p)
            if len(body) != p + 4:
                raise ProtocolError("malformed")
            return cmd_id, tag, Dwell(us / 1e6)
        if op == OP_HOME:
            if len(body) != p:
                raise ProtocolError("malformed")
            return cmd_id, tag, Home()
        if op == OP_MOVE:
            dur, n = struct.unpack_from("<IB", body, p)
            p += 5
            if n < 1 or n > len(AXES) or len(body) != p + 5 * n:
                raise ProtocolError("malformed")
            axes = {}
            for _ in range(n):
                aid, steps = struct.unpack_from("<Bi", body, p)
                p += 5
                if aid >= len(AXES) or AXES[aid] in axes:
                    raise ProtocolError("malformed")
                axes[AXES[aid]] = table[AXES[aid]].to_mm(steps)
            if dur == AUTO_DURATION:
                if n != 1:
                    raise ProtocolError("malformed")
                (a, v), = axes.items()
                if a.startswith("tendon"):
                    return cmd_id, tag, TendonPull(int(a[-1]), v)
                if a.startswith("fjm"):
                    return cmd_id, tag, FjmExtend(int(a[-1]), v)
                raise ProtocolError("malformed")
            return cmd_id, tag, Move(axes, dur / 1e6)
        raise ProtocolError("unknown")
    except struct.error as exc:
        raise ProtocolError("malformed") from exc


@dataclass
class Identity:
    """The board's IDENTIFY reply."""

    protocol_version: int
    firmware: tuple[int, int, int]
    boot_id: int
    queue_depth: int
    watchdog_ms: int
    time_scale: float
    table: AxisTable

    def describe(self) -> str:
        fw = ".".join(map(str, self.firmware))
        return (f"JammingSnake board, protocol {self.protocol_version}, firmware {fw}, "
                f"boot id {self.boot_id:08x}, queue depth {self.queue_depth}, "
                f"watchdog {self.watchdog_ms} ms"
                + (f", time scale {self.time_scale:g}" if self.time_scale != 1.0 else ""))


_ID_HEAD = "<HHBBBIBHIIIII"   # ack_seq, proto, fw x3, boot, qdepth, wd_ms, vac_ms,
#                               time_scale_ppm, cap_radius_um, tendon_polar_mdeg, bend_limit_mdeg
_ID_AXIS = "<BiiII"           # axis id, min_steps, max_steps, max_speed steps/s, steps/mm x1000


def encode_identify(ack_seq: int, ident: Identity) -> bytes:
    t = ident.table
    body = struct.pack(_ID_HEAD, ack_seq, ident.protocol_version, *ident.firmware,
                       ident.boot_id, ident.queue_depth, ident.watchdog_ms,
                       round(t.vacuum_switch_s * 1000), round(ident.time_scale * 1e6),
                       round(t.cap_radius_mm * 1000), round(t.tendon_polar_deg * 1000),
                       round(t.bend_limit_deg * 1000))
    body += struct.pack("<B4IIB", t.steer_joints,
                        *[round(a * 1000) for a in t.tendon_azimuths_deg],
                        round(t.segment_length_mm * 1000), len(t.axes))
    for a in t.axes:
        body += struct.pack(_ID_AXIS, AXIS_ID[a.name], a.min_steps, a.max_steps,
                            round(a.max_speed_mm_s * a.steps_per_mm),
                            round(a.steps_per_mm * 1000))
    return body


def decode_identify(body: bytes) -> tuple[int, Identity]:
    try:
        h = struct.unpack_from(_ID_HEAD, body, 0)
        p = struct.calcsize(_ID_HEAD)
        (ack_seq, proto, f1, f2, f3, boot, qd, wd, vac_ms, ts, cap_um, pol, bend) = h
        steer, az1, az2, az3, az4, seg_um, n = struct.unpack_from("<B4IIB", body, p)
        p += struct.calcsize("<B4IIB")
        axes = []
        for _ in range(n):
            aid, mn, mx, vmax, spm = struct.unpack_from(_ID_AXIS, body, p)
            p += struct.calcsize(_ID_AXIS)
            spm_f = spm / 1000.0
            axes.append(AxisSpec(AXES[aid], mn / spm_f, mx / spm_f, vmax / spm_f, spm_f))
        table = AxisTable(axes=tuple(axes), vacuum_switch_s=vac_ms / 1000.0,
                          cap_radius_mm=cap_um / 1000.0, tendon_polar_deg=pol / 1000.0,
                          tendon_azimuths_deg=(az1 / 1e3, az2 / 1e3, az3 / 1e3, az4 / 1e3),
                          bend_limit_deg=bend / 1000.0, steer_joints=steer,
                          segment_length_mm=seg_um / 1000.0)
    except (struct.error, IndexError, ValueError) as exc:
        raise ProtocolError(f"malformed IDENTIFY reply: {exc}") from exc
    return ack_seq, Identity(proto, (f1, f2, f3), boot, qd, wd, ts / 1e6, table)


@dataclass
class Status:
    """The board's STATUS reply (positions in micro-steps, AXES order)."""

    ack_seq: int
    boot_id: int
    state: int
    flags: int
    fault: int
    run_id: int
    last_done_id: int
    next_id: int
    queue_len: int
    executing_id: int
    jammed_mask: int
    target_jammed_mask: int
    positions: tuple[int, ...] = field(default_factory=tuple)
    uptime_ms: int = 0

    @property
    def homed(self) -> bool:
        return bool(self.flags & FLAG_HOMED)

    @property
    def retained(self) -> bool:
        return bool(self.flags & FLAG_RETAINED)

    @property
    def switching(self) -> bool:
        return bool(self.flags & FLAG_SWITCHING)

    @property
    def busy(self) -> bool:
        return self.state == STATE_RUNNING or self.queue_len > 0 or self.switching

    @property
    def fault_name(self) -> str:
        return FAULT_NAMES.get(self.fault, f"fault {self.fault}")

    def jammed(self, k: int) -> bool:
        return bool(self.jammed_mask >> (k - 1) & 1)

    def all_jammed(self) -> bool:
        return self.jammed_mask & 0x0F == 0x0F

    def positions_by_axis(self) -> dict[str, int]:
        return dict(zip(AXES, self.positions, strict=True))


_STATUS = "<HIBBBIIIBIBB9iI"


def encode_status(s: Status) -> bytes:
    return struct.pack(_STATUS, s.ack_seq, s.boot_id, s.state, s.flags, s.fault, s.run_id,
                       s.last_done_id, s.next_id, s.queue_len, s.executing_id, s.jammed_mask,
                       s.target_jammed_mask, *s.positions, s.uptime_ms)


def decode_status(body: bytes) -> Status:
    try:
        v = struct.unpack(_STATUS, body)
    except struct.error as exc:
        raise ProtocolError(f"malformed STATUS reply: {exc}") from exc
    return Status(*v[:12], positions=tuple(v[12:21]), uptime_ms=v[21])


def encode_ack(ack_seq: int, code: int, cmd_id: int, queue_free: int) -> bytes:
    return struct.pack("<HBIB", ack_seq, code, cmd_id, queue_free)


def decode_ack(body: bytes) -> tuple[int, int, int, int]:
    return struct.unpack("<HBIB", body)


def encode_nak(ack_seq: int, reason: str, cmd_id: int, expected_id: int, text: str) -> bytes:
    raw = text.encode("utf-8")[:160]
    return struct.pack("<HBII", ack_seq, NAK_CODES[reason], cmd_id, expected_id) + raw


def decode_nak(body: bytes) -> tuple[int, str, int, int, str]:
    ack_seq, code, cmd_id, expected = struct.unpack_from("<HBII", body, 0)
    return (ack_seq, NAK_REASONS.get(code, f"reason {code}"), cmd_id, expected,
            body[11:].decode("utf-8", "replace"))


def encode_busy(ack_seq: int, cmd_id: int, retry_after_ms: int) -> bytes:
    return struct.pack("<HIH", ack_seq, cmd_id, retry_after_ms)


def decode_busy(body: bytes) -> tuple[int, int, int]:
    return struct.unpack("<HIH", body)


def encode_done(cmd_id: int, tag: int, result: int, last_done_id: int) -> bytes:
    return struct.pack("<IIBI", cmd_id, tag, result, last_done_id)


def decode_done(body: bytes) -> tuple[int, int, int, int]:
    return struct.unpack("<IIBI", body)


def encode_begin_run(run_id: int, first_id: int) -> bytes:
    return struct.pack("<II", run_id, first_id)


def decode_begin_run(body: bytes) -> tuple[int, int]:
    return struct.unpack("<II", body)


def encode_sensors(ack_seq: int, readings_mn: dict[str, float]) -> bytes:
    """SENSORS body: ack_seq u16, n u8, then n x (name_len u8, name, value i32 in uN)."""
    body = struct.pack("<HB", ack_seq, len(readings_mn))
    for name, v in readings_mn.items():
        raw = name.encode("utf-8")[:32]
        body += struct.pack("<B", len(raw)) + raw + struct.pack("<i", round(v * 1000))
    return body


def decode_sensors(body: bytes) -> tuple[int, dict[str, float]]:
    try:
        ack_seq, n = struct.unpack_from("<HB", body, 0)
        p, out = 3, {}
        for _ in range(n):
            (ln,) = struct.unpack_from("<B", body, p)
            name = body[p + 1:p + 1 + ln].decode("utf-8", "replace")
            (v,) = struct.unpack_from("<i", body, p + 1 + ln)
            p += 5 + ln
            out[name] = v / 1000.0
    except struct.error as exc:
        raise ProtocolError(f"malformed SENSORS reply: {exc}") from exc
    return ack_seq, out
