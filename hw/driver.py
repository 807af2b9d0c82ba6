"""Host side of the board protocol, on pyserial.

``Driver(port).open()`` opens the serial port (a real STM32 board or the
emulator's pty), flushes stale input, identifies the board and checks the
protocol version.  ``execute(schedule, ...)`` streams a schedule with a
bounded window of unfinished commands, resends with exponential backoff on
timeouts, handles BUSY/NAK/duplicates, detects link loss and board resets,
journals intent/ack/done of every command (``hw.journal``) and resumes a
crashed or interrupted execution without repeating or skipping a step.

On any fault, on a refused command and on Ctrl-C the driver puts the robot in
its safe state (E-STOP: motors stopped, queue flushed, every FJM jammed, so the
robot holds its shape) before raising; if the link itself is dead the
board's 500 ms watchdog does the same.

Resume rules (``docs/protocol.md`` has the board side):
* same boot id: the board's ``last_done_id`` says exactly what completed;
* new boot id (the board was reset): refused unless ``accept_reset=True``
  (``--accept-reset``), which trusts the positions the board retained across
  the reset (backup SRAM) and continues; a cold board (nothing retained) must
  be homed and the schedule started over.
* before continuing, the vacuum state the schedule expects at that point is
  restored (a watchdog or reset jams every FJM) with host-internal commands,
  and the board's positions are checked against the journal.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import select
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from . import protocol as P
from .commands import (
    AXES,
    N_FJMS,
    AxisTable,
    Command,
    Home,
    Jam,
    MachineState,
    Release,
    check_schedule,
    command_duration_s,
    schedule_to_json,
)
from .errors import (
    AbortedError,
    BoardRejectedError,
    BoardResetError,
    HwError,
    InterlockViolation,
    JournalError,
    LinkLostError,
    PortError,
    ProtocolError,
)
from .journal import Journal, replay, schedule_sha256

PERMANENT_NAKS = {"malformed", "unknown", "range", "speed", "jammed", "bend", "state"}


@dataclass
class Progress:
    """Handed to the progress callback after every completed schedule step."""

    done: int            # schedule steps completed
    total: int
    index: int           # schedule index just completed
    cycle: int | None    # its FTL cycle annotation, if any
    eta_s: float         # estimated time to finish, s
    description: str


@dataclass
class ExecResult:
    """Outcome of :meth:`Driver.execute`."""

    status: str                     # 'completed'
    total: int
    executed: int                   # steps executed in this call (excludes resumed-over ones)
    skipped_done: int               # steps already done before this call (resume)
    elapsed_s: float
    resends: int
    resyncs: int
    boot_id: int
    final_positions: dict[str, int] = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)


@dataclass
class _Slot:
    cmd_id: int
    index: int | None
    cmd: Command
    frame_body: bytes
    sent_t: float = 0.0
    attempts: int = 0
    resend_t: float = 0.0
    acked: bool = False
    first_t: float = 0.0


class Driver:
    """A connection to one board.

    Parameters
    ----------
    port : serial device path (``/dev/ttyACM0``, an emulator's ``/tmp/jsnake-board-*``).
    window : most commands accepted-but-unfinished at once (capped by the queue depth).
    resend_s : first resend timeout, s (doubles per attempt up to ``resend_max_s``).
    link_timeout_s : no valid frame from the board for this long -> link lost.
    heartbeat_s : status/heartbeat interval while streaming (<< the 500 ms watchdog).
    stall_s : a command the board keeps answering BUSY to (or silently ignores while
        it answers STATUS) for this long -> HwError (the board is stuck).
    """

    def __init__(self, port: str, *, baudrate: int = 1_000_000, window: int = 8,
                 resend_s: float = 0.03, resend_max_s: float = 0.4,
                 link_timeout_s: float = 1.5, heartbeat_s: float = 0.1,
                 identify_timeout_s: float = 1.0, stall_s: float = 10.0):
        self.port = port
        self.baudrate = baudrate
        self.window = window
        self.resend_s = resend_s
        self.resend_max_s = resend_max_s
        self.link_timeout_s = link_timeout_s
        self.heartbeat_s = heartbeat_s
        self.identify_timeout_s = identify_timeout_s
        self.stall_s = stall_s
        self._ser = None
        self._fd = -1
        self._outbuf = bytearray()
        self._dec = P.FrameDecoder()
        self._seq = random.getrandbits(16)
        self.identity: P.Identity | None = None
        self.table: AxisTable | None = None
        self.boot_id: int | None = None
        self._last_rx = 0.0
        self._last_tx = 0.0
        self.stats = {"resends": 0, "resyncs": 0, "busy": 0, "naks": 0, "rx_frames": 0,
                      "tx_frames": 0}
        self.rtts: list[float] = []

    # ---- port ------------------------------------------------------------
    def open(self) -> P.Identity:
        """Open the port, flush it, identify the board; raises PortError (exit 2)."""
        import serial  # pyserial; imported here so hw.commands/protocol need nothing
        if not os.path.exists(self.port):
            raise PortError(
                f"serial port {self.port} does not exist.  Plug in the board (it appears as "
                "/dev/ttyACM*), or start the emulator with `jsnake emulate` and pass the path "
                "it prints; `jsnake execute` without --port starts one for you.", port=self.port)
        try:
            self._ser = serial.Serial(self.port, self.baudrate, timeout=0, write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(
                f"cannot open serial port {self.port}: {exc}.  Check that it is the board's "
                "port (not a file or another device), that no other program holds it, and "
                "that you may use it (dialout group).", port=self.port) from exc
        self._fd = self._ser.fileno()
        with contextlib.suppress(Exception):
            self._ser.reset_input_buffer()
        self._last_rx = time.monotonic()
        try:
            ident = self.identify(timeout=self.identify_timeout_s)
        except LinkLostError as exc:
            self.close()
            raise PortError(
                f"no JammingSnake board answered on {self.port} within "
                f"{self.identify_timeout_s:g} s.  Is this the right port, is the board powered "
                "and running protocol v1 firmware (or the emulator running)?",
                port=self.port) from exc
        if ident.protocol_version != P.PROTOCOL_VERSION:
            self.close()
            raise PortError(
                f"the device on {self.port} speaks protocol {ident.protocol_version}, this "
                f"host speaks {P.PROTOCOL_VERSION}: update the firmware or the host.",
                port=self.port)
        return ident

    def close(self) -> None:
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
        self._ser = None
        self._fd = -1

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- low level -----------------------------------------------------
    def _send(self, ptype: int, body: bytes = b"", defer: bool = False) -> int:
        """Send one packet (``defer``: buffer it until :meth:`_flush`); returns its seq."""
        self._seq = (self._seq + 1) & 0xFFFF
        self._outbuf += P.encode_packet(ptype, self._seq, body)
        self.stats["tx_frames"] += 1
        if not defer:
            self._flush()
        return self._seq

    def _flush(self) -> None:
        if not self._outbuf:
            return
        frame, self._outbuf = bytes(self._outbuf), bytearray()
        try:
            self._ser.write(frame)
        except Exception as exc:
            raise LinkLostError(f"writing to {self.port} failed ({exc}): the board or the "
                                "cable is gone.") from exc
        self._last_tx = time.monotonic()

    def _poll(self, wait: float) -> list[P.Packet]:
        """Packets that arrive within ``wait`` s (returns as soon as any arrive)."""
        try:
            r, _, _ = select.select([self._fd], [], [], max(0.0, wait))
        except (OSError, ValueError) as exc:
            raise LinkLostError(f"{self.port} closed ({exc}).") from exc
        if not r:
            return []
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return []
        except OSError as exc:
            if exc.errno == errno.EIO:
                raise LinkLostError(f"{self.port} hung up (the board or emulator went away)."
                                    ) from exc
            raise
        if not data:
            return []
        pkts = self._dec.feed(data)
        if pkts:
            self._last_rx = time.monotonic()
            self.stats["rx_frames"] += len(pkts)
        return pkts

    def request(self, ptype: int, body: bytes = b"", reply: tuple[int, ...] = (P.ACK,),
                timeout: float | None = None, on_other: Callable | None = None) -> P.Packet:
        """Send a request and wait for the reply whose ack_seq matches, resending
        with backoff; LinkLostError after ``timeout`` (default link timeout)."""
        timeout = self.link_timeout_s if timeout is None else timeout
        t_end = time.monotonic() + timeout
        delay = self.resend_s
        while True:
            seq = self._send(ptype, body)
            t_sent = time.monotonic()
            t_resend = t_sent + delay
            while True:
                now = time.monotonic()
                if now >= t_end:
                    raise LinkLostError(
                        f"the board on {self.port} did not answer "
                        f"{P.TYPE_NAMES.get(ptype, ptype)} for {timeout:.1f} s (link lost).")
                for pkt in self._poll(min(t_resend, t_end) - now):
                    if pkt.type in reply + (P.NAK,) and len(pkt.body) >= 2 and \
                            struct.unpack_from("<H", pkt.body)[0] == seq:
                        self.rtts.append(time.monotonic() - t_sent)
                        return pkt
                    if on_other is not None:
                        on_other(pkt)
                if time.monotonic() >= t_resend:
                    break
            self.stats["resends"] += 1
            delay = min(self.resend_max_s, delay * 2)

    def identify(self, timeout: float | None = None) -> P.Identity:
        pkt = self.request(P.IDENTIFY_REQ, reply=(P.IDENTIFY,), timeout=timeout)
        if pkt.type != P.IDENTIFY:
            raise ProtocolError(f"the board refused IDENTIFY: {P.decode_nak(pkt.body)[4]}")
        _, ident = P.decode_identify(pkt.body)
        self.identity, self.table, self.boot_id = ident, ident.table, ident.boot_id
        return ident

    def status(self, timeout: float | None = None) -> P.Status:
        pkt = self.request(P.STATUS_REQ, reply=(P.STATUS,), timeout=timeout)
        return P.decode_status(pkt.body)

    def sensors(self) -> dict[str, float]:
        """Checkpoint force-sensor readings, mN."""
        pkt = self.request(P.SENSORS_REQ, reply=(P.SENSORS,))
        return P.decode_sensors(pkt.body)[1]

    def _simple(self, ptype: int, body: bytes = b"", what: str = "") -> None:
        pkt = self.request(ptype, body)
        if pkt.type == P.NAK:
            _, reason, _, _, text = P.decode_nak(pkt.body)
            raise BoardRejectedError(f"the board refused {what or P.TYPE_NAMES[ptype]}: "
                                     f"{reason} ({text}).", reason=reason)

    def clear_fault(self) -> None:
        self._simple(P.CLEAR_FAULT)

    def accept_positions(self) -> None:
        self._simple(P.ACCEPT_POSITIONS)

    def begin_run(self, run_id: int, first_id: int) -> None:
        self._simple(P.BEGIN_RUN, P.encode_begin_run(run_id, first_id))

    def estop(self, timeout: float = 0.6) -> bool:
        """E-STOP: motors stop, queue flushed, every FJM jams, fault latched.  True if acked."""
        try:
            self.request(P.ESTOP, timeout=timeout)
            return True
        except (LinkLostError, HwError):
            return False

    def safe_state(self) -> bool:
        """Put the robot in its safe state (motors stopped, every FJM jammed) if the link
        allows; else rely on the board's watchdog.  True if the board confirmed."""
        if self._ser is None:
            return False
        ok = self.estop()
        if ok:
            with contextlib.suppress(HwError):
                st = self.status(timeout=0.5)
                ok = st.target_jammed_mask & 0x0F == 0x0F and st.executing_id == 0
        return ok

    # ---- synchronous helpers ---------------------------------------------------
    def run_commands(self, cmds: list[Command], *, progress=None) -> ExecResult:
        """Execute a few host-internal commands (e.g. ``[Home()]``) without a journal."""
        return self.execute(cmds, journal_path=None, progress=progress)

    def home(self) -> ExecResult:
        """Home the board (vent every FJM, drive every axis to 0 mm)."""
        return self.run_commands([Home()])

    # ---- streaming -------------------------------------------------------
    def execute(self, schedule: list[Command], *, journal_path: str | None = None,
                resume: bool = False, accept_reset: bool = False, recover: bool = True,
                home_first: bool | None = None, sensor_period_s: float | None = 0.1,
                progress: Callable[[Progress], None] | None = None) -> ExecResult:
        """Stream ``schedule`` to the board and wait until every step completed.

        journal_path : append-only journal (created; with ``resume`` continued).
        resume : continue the execution recorded in ``journal_path``.
        accept_reset : after a board reset, trust its retained positions and continue.
        recover : after a watchdog trip or a short link outage, clear the fault,
            restore the expected vacuum state and continue (else: raise).
        home_first : send a host-internal ``Home`` before a fresh run (default: if the
            schedule does not start with Home).
        progress : callback(Progress) after every completed step.
        sensor_period_s : poll the checkpoint force sensors every this many seconds of
            board time (host period = this x the board's time scale, at least 5 ms; an
            instantaneous emulator is not sampled) while streaming with a journal, and
            journal non-empty readings as ``sensors`` records (mN); None: never.

        Raises BoardRejectedError (refused command), LinkLostError, BoardResetError,
        JournalError, InterlockViolation (checked before anything moves) or
        AbortedError (Ctrl-C); the robot is put in its safe state first.
        """
        if self.identity is None:
            raise HwError("execute() before open()")
        ex = _Execution(self, schedule, journal_path, resume, accept_reset, recover,
                        home_first, progress)
        ex.sensor_period_s = sensor_period_s
        try:
            return ex.run()
        except KeyboardInterrupt as exc:
            confirmed = self.safe_state()
            ex.note_fault("interrupted", "Ctrl-C")
            raise AbortedError(
                "execution interrupted (Ctrl-C); the robot was put in its safe state "
                + ("(confirmed by the board: motors stopped, every FJM jammed)"
                   if confirmed else "(by its watchdog: the link did not confirm)")
                + (f".  Continue with --resume --journal {journal_path}." if journal_path
                   else ".")) from exc
        except (LinkLostError, BoardRejectedError, BoardResetError, JournalError,
                ProtocolError, HwError) as exc:
            if not isinstance(exc, InterlockViolation):
                self.safe_state()
            ex.note_fault(type(exc).__name__, exc.message)
            raise
        finally:
            ex.close()


class _Execution:
    """One call of Driver.execute (kept separate for readability)."""

    def __init__(self, drv: Driver, schedule, journal_path, resume, accept_reset, recover,
                 home_first, progress):
        self.d = drv
        self.schedule = list(schedule)
        self.n = len(self.schedule)
        self.accept_reset = accept_reset
        self.recover = recover
        self.progress = progress
        self.journal: Journal | None = None
        self.journal_path = journal_path
        self.resume = resume
        self.table = drv.table
        self.t0 = time.monotonic()
        self.done: set[int] = set()
        self.inflight: OrderedDict[int, _Slot] = OrderedDict()
        self.internal: list[Command] = []        # host-internal commands to send first
        self.next_index = 0
        self.next_id = 1
        self.executed = 0
        self.skipped_done = 0
        self.resyncs = 0
        self.window = max(1, min(drv.window, drv.identity.queue_depth))
        self.sensor_period_s: float | None = None
        self._sensor_seqs: set[int] = set()
        sj = schedule_to_json(self.schedule)
        self.sha = schedule_sha256(sj)
        if home_first is None:
            home_first = not (self.schedule and isinstance(self.schedule[0], Home))
        self.home_first = home_first
        # the states the schedule passes through, from the state after Home
        self.states_before = [MachineState()]
        self.states_before += check_schedule(self.schedule, self.table, MachineState())
        self.remaining_nominal = [command_duration_s(c, s, self.table)
                                  for c, s in zip(self.schedule, self.states_before,
                                                  strict=False)]

    # ---- journal ------------------------------------------------------
    def _j(self, rtype, sync: bool = True, **kw):
        if self.journal is not None:
            self.journal.append(rtype, sync=sync, **kw)

    def note_fault(self, reason, message):
        with contextlib.suppress(Exception):
            self._j("fault", reason=reason, message=message)

    def close(self):
        if self.journal is not None:
            self.journal.close()

    # ---- setup ----------------------------------------------------------------
    def run(self) -> ExecResult:
        d = self.d
        self._rem_nominal = sum(self.remaining_nominal)
        if self.resume:
            if not self.journal_path:
                raise JournalError("--resume needs --journal FILE (the journal of the run to "
                                   "continue).")
            rs = replay(self.journal_path)
            if rs.schedule_sha256 != self.sha or rs.n != self.n:
                raise JournalError(
                    f"journal {self.journal_path} belongs to another schedule (hash "
                    f"{rs.schedule_sha256[:12]} vs {self.sha[:12]}): resume with the same "
                    "plan file.")
            self.run_id = rs.run_id
            self.journal = Journal.open_existing(self.journal_path)
            if rs.completed:
                self.skipped_done = self.n
                return self._result()
            self.done = set(rs.done)
            self._id_map = dict(rs.id_to_index)
            if rs.last_boot_id is not None and rs.last_boot_id != d.boot_id:
                self._handle_reset(f"boot id changed from {rs.last_boot_id:08x} to "
                                   f"{d.boot_id:08x} since the journal was written")
            self._j("boot", boot_id=d.boot_id, firmware=list(d.identity.firmware),
                    protocol=d.identity.protocol_version, resumed=True)
            self._resync("resume", initial=True)
            self.skipped_done = len(self.done)
            self._rem_nominal -= sum(self.remaining_nominal[i] for i in self.done)
        else:
            self.run_id = random.getrandbits(32) or 1
            if self.journal_path:
                self.journal = Journal.create(self.journal_path, run_id=self.run_id,
                                              schedule_sha=self.sha, n=self.n, port=d.port)
                self._j("boot", boot_id=d.boot_id, firmware=list(d.identity.firmware),
                        protocol=d.identity.protocol_version)
            st = d.status()
            if st.fault:
                d.clear_fault()
            if st.busy:
                self._wait_idle()
            d.begin_run(self.run_id, st.last_done_id + 1 if st.run_id == self.run_id else 1)
            self.next_id = 1
            self._id_map = {}
            if self.home_first:
                self.internal.append(Home())
            elif not (self.schedule and isinstance(self.schedule[0], Home)):
                st = d.status()
                if not st.homed or any(st.positions) or st.target_jammed_mask & 0x0F:
                    raise BoardResetError(
                        f"the board on {d.port} is not in its home state (homed, every axis "
                        "at 0 mm, every FJM released), which a schedule without a leading Home "
                        "assumes: let the driver home it first.")
        self._stream()
        self._j("end", status="completed")
        return self._result()

    def _result(self) -> ExecResult:
        d = self.d
        st = d.status()
        return ExecResult("completed", self.n, self.executed, self.skipped_done,
                          time.monotonic() - self.t0, d.stats["resends"], self.resyncs,
                          st.boot_id, st.positions_by_axis(),
                          {"rtt_median_s": _median(d.rtts), **d.stats})

    # ---- streaming loop ------------------------------------------------------
    def _next_to_send(self):
        if self.internal:
            return None, self.internal[0]
        while self.next_index < self.n and self.next_index in self.done:
            self.next_index += 1
        if self.next_index < self.n:
            return self.next_index, self.schedule[self.next_index]
        return "end", None

    def _stream(self) -> None:
        d = self.d
        last_status_req = 0.0
        status_seq = None
        last_sensor_req = 0.0
        self._sensor_seqs: set[int] = set()
        ts = d.identity.time_scale
        period = None
        if self.journal is not None and self.sensor_period_s and ts > 0:
            period = max(0.005, self.sensor_period_s * ts)   # board time -> host time
        while True:
            if len(self.done) >= self.n and not self.internal and not self.inflight:
                return
            now = time.monotonic()
            # fill the window: journal the intents (one fsync), then send them
            fresh = []
            while len(self.inflight) < self.window:
                idx, cmd = self._next_to_send()
                if idx == "end":
                    break
                if idx is None:
                    self.internal.pop(0)
                else:
                    self.next_index += 1
                fresh.append(self._issue(idx, cmd))
            if fresh:
                if self.journal is not None:
                    self.journal.sync()
                for slot in fresh:
                    self._transmit(slot)
            now = time.monotonic()
            # resend timed-out commands (in id order: the board accepts ids in order)
            for slot in self.inflight.values():
                # never faster than every 5 ms per command (no resend storms on NAK gap)
                if not slot.acked and now >= slot.resend_t and now - slot.sent_t >= 0.005:
                    self._transmit(slot, resend=True)
            # status doubles as heartbeat and as the completion report
            if now - last_status_req >= d.heartbeat_s:
                status_seq = d._send(P.STATUS_REQ, defer=True)
                last_status_req = now
            if period and now - last_sensor_req >= period:
                if len(self._sensor_seqs) > 8:
                    self._sensor_seqs.clear()
                self._sensor_seqs.add(d._send(P.SENSORS_REQ, defer=True))
                last_sensor_req = now
            d._flush()
            stuck = [sl for sl in self.inflight.values()
                     if not sl.acked and sl.first_t and now - sl.first_t > d.stall_s]
            if stuck:
                raise HwError(
                    f"the board on {d.port} answers but has not accepted command "
                    f"{stuck[0].cmd_id} ({stuck[0].cmd.describe()}) for {d.stall_s:g} s "
                    f"({stuck[0].attempts} attempts): it is stuck; the robot was put in its "
                    "safe state.  Check the board, then continue with --resume.")
            if now - d._last_rx > d.link_timeout_s:
                raise LinkLostError(
                    f"the board on {d.port} has been silent for {d.link_timeout_s:g} s: link "
                    "lost.  Its watchdog has stopped the motors and jammed every FJM.  Check "
                    "the cable/power, then continue with --resume.")
            wait = min([max(s.resend_t, s.sent_t + 0.005) for s in self.inflight.values()
                        if not s.acked] + [last_status_req + d.heartbeat_s]) - time.monotonic()
            for pkt in d._poll(max(0.0, min(wait, 0.02))):
                action = self._on_packet(pkt, status_seq)
                if action is not None:
                    self._resync(action)
                    last_status_req = 0.0
                    break

    def _issue(self, idx, cmd: Command) -> _Slot:
        """Assign the next command id and journal the intent (synced before sending)."""
        cid = self.next_id
        self.next_id += 1
        tag = P.NO_TAG if idx is None else idx
        body = P.encode_command_body(cid, tag, cmd, self.table)
        slot = _Slot(cid, idx, cmd, body)
        self._id_map[cid] = idx
        self._j("intent", sync=False, index=idx, id=cid, boot_id=self.d.boot_id,
                op=cmd.to_json())
        self.inflight[cid] = slot
        return slot

    def _transmit(self, slot: _Slot, resend: bool = False) -> None:
        now = time.monotonic()
        if resend:
            self.d.stats["resends"] += 1
        self.d._send(P.COMMAND, slot.frame_body, defer=True)
        slot.attempts += 1
        slot.sent_t = now
        if not slot.first_t:
            slot.first_t = now
        slot.resend_t = now + min(self.d.resend_max_s,
                                  self.d.resend_s * (2 ** min(slot.attempts - 1, 16)))

    def _mark_done_upto(self, last_done_id: int) -> None:
        for cid in list(self.inflight):
            if cid > last_done_id:
                break
            slot = self.inflight.pop(cid)
            if not slot.acked:
                self._j("ack", sync=False, index=slot.index, id=cid, boot_id=self.d.boot_id)
            self._complete(slot.index, cid)

    def _complete(self, idx, cid) -> None:
        self._j("done", sync=False, index=idx, id=cid, boot_id=self.d.boot_id)
        if idx is None:
            return
        if idx in self.done:
            raise JournalError(f"schedule step {idx} reported complete twice (protocol bug).")
        self.done.add(idx)
        self.executed += 1
        if self.progress is not None:
            ts = self.d.identity.time_scale
            self._rem_nominal -= self.remaining_nominal[idx]
            rem = max(0.0, self._rem_nominal)
            elapsed = time.monotonic() - self.t0
            per = elapsed / max(1, self.executed)
            eta = max(rem * ts, per * (self.n - len(self.done))) if ts > 0 else \
                per * (self.n - len(self.done))
            self.progress(Progress(len(self.done), self.n, idx, self.schedule[idx].cycle, eta,
                                   self.schedule[idx].describe()))

    def _on_packet(self, pkt: P.Packet, status_seq) -> str | None:
        """Handle one packet while streaming; returns a resync reason or None."""
        d = self.d
        t = pkt.type
        try:
            if t == P.ACK:
                _, code, cid, _free = P.decode_ack(pkt.body)
                slot = self.inflight.get(cid)
                if slot is not None and not slot.acked:
                    slot.acked = True
                    d.rtts.append(time.monotonic() - slot.sent_t)
                    self._j("ack", sync=False, index=slot.index, id=cid, boot_id=d.boot_id)
            elif t == P.DONE:
                cid, _tag, result, last_done = P.decode_done(pkt.body)
                if result == P.DONE_COMPLETED:
                    self._mark_done_upto(cid)
            elif t == P.BUSY:
                _, cid, retry_ms = P.decode_busy(pkt.body)
                d.stats["busy"] += 1
                slot = self.inflight.get(cid)
                if slot is not None and not slot.acked:
                    # back off the whole unacked tail: the board takes ids in order
                    t_next = time.monotonic() + max(retry_ms / 1000.0, 0.002)
                    for s in self.inflight.values():
                        if not s.acked and s.cmd_id >= cid:
                            s.resend_t = max(s.resend_t, t_next) if s.cmd_id > cid else t_next
            elif t == P.NAK:
                ack_seq, reason, cid, expected, text = P.decode_nak(pkt.body)
                d.stats["naks"] += 1
                if reason == "gap":
                    acked_ids = [c for c, s in self.inflight.items() if s.acked]
                    if acked_ids and expected <= max(acked_ids):
                        return "the board forgot accepted commands"
                    for s in self.inflight.values():
                        if not s.acked and s.cmd_id >= expected:
                            s.resend_t = time.monotonic()
                    return None
                if cid in self.inflight and reason in PERMANENT_NAKS:
                    slot = self.inflight[cid]
                    where = (f"schedule step {slot.index}" if slot.index is not None
                             else "a host-internal command")
                    raise BoardRejectedError(
                        f"the board refused {where} ({slot.cmd.describe()}): {reason}: {text}.  "
                        "The robot was put in its safe state; fix the schedule.",
                        reason=reason, index=slot.index)
                if reason in ("fault", "no_run", "not_homed"):
                    return f"board reports {reason}: {text}"
            elif t == P.SENSORS:
                ack_seq, readings = P.decode_sensors(pkt.body)
                if ack_seq in self._sensor_seqs:
                    self._sensor_seqs.discard(ack_seq)
                    if readings:
                        self._j("sensors", sync=False, readings=readings, boot_id=d.boot_id,
                                source="board")
            elif t == P.STATUS:
                st = P.decode_status(pkt.body)
                if st.ack_seq != status_seq:
                    return None          # a stale (delayed/duplicated) reply
                if st.boot_id != d.boot_id:
                    return "boot id changed"
                if st.run_id == self.run_id:
                    self._mark_done_upto(st.last_done_id)
                if st.fault:
                    return f"fault {st.fault_name}"
                acked = [c for c, s in self.inflight.items() if s.acked]
                if acked and st.next_id <= max(acked):
                    return "the board forgot accepted commands"
        except (struct.error, ProtocolError):
            return None
        return None

    # ---- recovery -----------------------------------------------------------
    def _wait_idle(self, timeout: float = 3600.0) -> P.Status:
        t_end = time.monotonic() + timeout
        while True:
            st = self.d.status()
            if not st.busy or st.fault:
                return st
            if time.monotonic() > t_end:
                raise LinkLostError("the board stayed busy too long while resynchronising.")
            time.sleep(min(self.d.heartbeat_s, 0.02))

    def _handle_reset(self, why: str) -> None:
        d = self.d
        if not self.accept_reset:
            raise BoardResetError(
                f"the board was reset ({why}).  Its positions are not trusted: pass "
                "--accept-reset to continue from the positions it retained (check the robot "
                "first), or home it and start the schedule again without --resume.")
        st = d.status()
        if not st.homed:
            if not st.retained:
                raise BoardResetError(
                    f"the board was power-cycled ({why}) and retained no positions: home it "
                    "and start the schedule again without --resume.")
            d.accept_positions()
        self._j("boot", boot_id=d.boot_id, firmware=list(d.identity.firmware),
                protocol=d.identity.protocol_version, accepted_reset=True)

    def _resync(self, reason: str, initial: bool = False) -> None:
        """Bring host and board back into agreement after a fault, reset or resume."""
        d = self.d
        self.resyncs += 0 if initial else 1
        d.stats["resyncs"] = self.resyncs
        old_boot = d.boot_id
        st = d.status()
        if st.boot_id != old_boot:
            d.identify()
            self.table = d.table
            self._handle_reset(f"boot id {old_boot:08x} -> {d.boot_id:08x}")
            st = d.status()
        if (st.fault and not self.recover and not initial):
            raise HwError(f"the board latched a fault ({st.fault_name}) during execution; the "
                          "robot holds its shape.  Continue with --resume.")
        if st.busy and not st.fault:
            st = self._wait_idle()
        if st.fault:
            d.clear_fault()
            st = d.status()
        if st.run_id != self.run_id:
            if st.run_id == 0 or not self.inflight and not self.done and not self.resume:
                d.begin_run(self.run_id, st.last_done_id + 1)
                st = d.status()
            else:
                raise JournalError(
                    f"the board is in another run ({st.run_id:08x}, ours {self.run_id:08x}): "
                    "something else used it since; home it and start again.")
        last_done = st.last_done_id
        # everything with id <= last_done completed (FIFO); the rest is void
        self._mark_done_upto(last_done)
        for cid, idx in sorted(self._id_map.items()):
            if cid <= last_done and idx is not None and idx not in self.done:
                self._j("done", index=idx, id=cid, boot_id=d.boot_id, recovered=True)
                self.done.add(idx)
                self.executed += 0 if initial else 1
        self.inflight.clear()
        self._id_map = {k: v for k, v in self._id_map.items() if k <= last_done}
        self.next_id = st.next_id
        self._j("resync", last_done_id=last_done, next_id=st.next_id, boot_id=d.boot_id,
                reason=reason)
        self.next_index = 0
        while self.next_index in self.done:
            self.next_index += 1
        if any(i in self.done for i in range(self.next_index, self.n)):
            raise JournalError("the journal has completed steps after an incomplete one; it "
                               "does not describe a single in-order execution.")
        self.internal = []
        if not st.homed:
            if st.retained and self.accept_reset:
                d.accept_positions()
                st = d.status()
            elif self.home_first and not self.done:
                self.internal = [Home()]
            else:
                raise BoardResetError(
                    f"the board on {d.port} is not homed ({reason})"
                    + ("; it retained its positions across a reset: pass --accept-reset to "
                       "trust them (check the robot first), or" if st.retained else ";")
                    + " home it and start the schedule again without --resume.")
        if self.next_index >= self.n:
            return
        exp_before = self.states_before[self.next_index]
        exp_after = self.states_before[self.next_index + 1]
        if st.homed and not self.internal:
            pos = st.positions_by_axis()
            for a in AXES:
                lo = min(exp_before.positions[a], exp_after.positions[a]) - 1
                hi = max(exp_before.positions[a], exp_after.positions[a]) + 1
                if not lo <= pos[a] <= hi:
                    raise JournalError(
                        f"after {reason}, the board's {a} is at {self.table[a].to_mm(pos[a]):.3f}"
                        f" mm but schedule step {self.next_index} expects "
                        f"{self.table[a].to_mm(exp_before.positions[a]):.3f} mm: the robot was "
                        "moved outside this execution; home it and start again.")
            # restore the vacuum state the schedule expects (watchdog/reset jam everything);
            # an FJM the next step jams anyway is left jammed (no needless release)
            nxt = self.schedule[self.next_index]
            for k in range(1, N_FJMS + 1):
                want = exp_before.jammed[k] or (isinstance(nxt, Jam) and nxt.fjm == k)
                have = bool(st.target_jammed_mask >> (k - 1) & 1)
                if want != have:
                    self.internal.append(Jam(k) if want else Release(k))


def _median(xs):
    if not xs:
        return None
    s = sorted(xs)
    return s[len(s) // 2]
