"""The JammingSnake board, emulated on a real pseudo-terminal.

``Emulator`` opens a pty (``os.openpty``, raw mode), publishes its slave side
under a stable symlink (``/tmp/jsnake-board-<pid>`` or a path you choose) and
runs the board "firmware" in its own thread: protocol v1 (``docs/protocol.md``),
a command queue, per-axis step counts and speed limits, vacuum switching
(~2 s, scaled by ``time_scale``), the 500 ms host watchdog, and the board-side
interlocks of :mod:`hw.commands` (no motion of a jammed FJM in the world, no
head bend beyond the tendon-travel equivalent of 15 deg, travel and speed
limits).  Checkpoint force sensors come from a pluggable model
``model(board_state: dict, t: float) -> {name: mN}``.

Fault injection is a side channel: :attr:`Emulator.faults` (a Python API:
``emu.faults.inject("drop", count=3)``), random per-frame rates from a spec
string (``"mix=0.01,seed=3"``, the CLI's ``--faults``), and, for a running
``jsnake emulate``, a control FIFO at ``<path>.ctl`` taking the same spec
syntax one line at a time (``echo reset > /tmp/jsnake-board-123.ctl``).

Kinds: ``drop``, ``corrupt``, ``duplicate``, ``reorder``, ``delay`` (per frame,
either direction), ``noise`` (garbage bytes), ``busy`` (a burst of BUSY
replies), ``reset`` (board reset mid-move: a new boot id, motors stop, every
FJM jams, positions retained in backup SRAM but not trusted until accepted),
``disconnect`` (the link goes dead for a while).

``time_scale`` multiplies every physical duration (moves, dwells, vacuum
switching): 1 is real time, 0.01 is 100x faster, 0 makes them instantaneous.
The watchdog is never scaled (it is about the host link).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import random
import select
import stat
import struct
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from . import protocol as P
from .commands import (
    AXES,
    N_FJMS,
    PROTOTYPE_AXES,
    AxisTable,
    BendRef,
    Command,
    Dwell,
    Home,
    Jam,
    MachineState,
    Release,
    apply_command,
    check_command,
    command_targets,
)
from .errors import HwInputError, ProtocolError

FIRMWARE_VERSION = (1, 0, 0)
FRAME_FAULTS = ("drop", "corrupt", "duplicate", "reorder", "delay", "noise")
FAULT_KINDS = FRAME_FAULTS + ("busy", "reset", "disconnect")
SensorModel = Callable[[dict, float], dict]


def no_sensors(board_state: dict, t: float) -> dict:
    """The default sensor model: no checkpoint sensors fitted."""
    return {}


# --------------------------------------------------------------------------
# Fault injection
# --------------------------------------------------------------------------
@dataclass
class FaultInjector:
    """Side-channel fault injection.

    ``rates``: kind -> probability per frame (frame faults, ``disconnect``),
    per command (``busy``) or per command start (``reset``).  ``inject`` queues
    one-shot faults that fire on the next opportunity.  ``counts`` records
    what actually fired.  Parameters: ``delay_s`` (delay), ``noise_bytes``,
    ``busy_burst`` (BUSY replies per burst), ``disconnect_s``.
    """

    rates: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    delay_s: float = 0.08
    noise_bytes: int = 12
    busy_burst: int = 4
    disconnect_s: float = 0.25
    counts: collections.Counter = field(default_factory=collections.Counter)

    def __post_init__(self):
        self._rng = random.Random(self.seed)
        self._pending: list[dict] = []
        self._lock = threading.Lock()
        for k in self.rates:
            if k not in FAULT_KINDS:
                raise HwInputError(f"unknown fault kind {k!r}; known: {', '.join(FAULT_KINDS)}")

    def inject(self, kind: str, count: int = 1, direction: str = "both", **params) -> None:
        """Queue ``count`` one-shot faults of ``kind``.  ``direction`` for frame
        faults: 'rx' (host->board), 'tx' (board->host) or 'both'.  ``reset``
        takes ``when='now'|'move'`` (default 'move': halfway through the next
        move); ``disconnect`` takes ``seconds``; ``busy`` takes ``burst``;
        ``delay`` takes ``seconds``."""
        if kind not in FAULT_KINDS:
            raise HwInputError(f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}")
        with self._lock:
            for _ in range(count):
                self._pending.append(dict(kind=kind, direction=direction, **params))

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def _take(self, kind: str, direction: str | None = None) -> dict | None:
        with self._lock:
            for i, f in enumerate(self._pending):
                if f["kind"] == kind and (direction is None or f["direction"] in
                                          ("both", direction)):
                    return self._pending.pop(i)
        return None

    def frame_fault(self, direction: str) -> dict | None:
        """Which fault (if any) hits the next frame going ``direction``."""
        for kind in FRAME_FAULTS:
            f = self._take(kind, direction)
            if f is not None:
                return f
        for kind in FRAME_FAULTS:
            r = self.rates.get(kind, 0.0)
            if r and self._rng.random() < r:
                return {"kind": kind}
        return None

    def want(self, kind: str) -> dict | None:
        """A non-frame fault of ``kind`` due now (one-shot or by rate)."""
        f = self._take(kind)
        if f is not None:
            return f
        r = self.rates.get(kind, 0.0)
        if r and self._rng.random() < r:
            return {"kind": kind}
        return None

    def rng(self) -> random.Random:
        return self._rng


def parse_fault_spec(spec: str | None) -> FaultInjector:
    """``"drop=0.01,corrupt=0.005,seed=3"``, ``"mix=0.01"`` (every kind, total
    rate 0.01 split evenly), plus ``delay_s=``, ``noise_bytes=``, ``busy_burst=``,
    ``disconnect_s=``.  Raises HwInputError naming the bad item."""
    fi = FaultInjector()
    if not spec:
        return fi
    rates: dict[str, float] = {}
    kw: dict = {}
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        key, _, val = item.partition("=")
        try:
            if key == "seed":
                kw["seed"] = int(val)
            elif key in ("delay_s", "disconnect_s"):
                kw[key] = float(val)
            elif key in ("noise_bytes", "busy_burst"):
                kw[key] = int(val)
            elif key == "mix":
                for k in FAULT_KINDS:
                    rates[k] = float(val) / len(FAULT_KINDS)
            elif key in FAULT_KINDS:
                rates[key] = float(val)
            else:
                raise ValueError("unknown key")
        except ValueError as exc:
            raise HwInputError(
                f"--faults: bad item {item!r} ({exc}).  Use kind=rate with kinds "
                f"{', '.join(FAULT_KINDS)}, or mix=RATE, seed=N, delay_s=, noise_bytes=, "
                "busy_burst=, disconnect_s=.") from exc
    for k, r in rates.items():
        if not 0 <= r <= 1:
            raise HwInputError(f"--faults: rate of {k} is {r}, expected 0..1.")
    return FaultInjector(rates=rates, **kw)


# --------------------------------------------------------------------------
# The emulator
# --------------------------------------------------------------------------
_INSTANCES = collections.Counter()


@dataclass
class _Exec:
    cmd_id: int
    tag: int
    cmd: Command
    t0: float
    t_end: float
    start: dict[str, int]
    targets: dict[str, int]
    vent_until: float = 0.0      # Home: venting phase before the axes move


class Emulator:
    """The board on a pseudo-terminal (see the module docstring).

    Parameters
    ----------
    path : symlink to publish the pty under (default ``/tmp/jsnake-board-<pid>``,
        with ``-<n>`` appended for further instances in the same process).
    time_scale : multiplier on physical durations (1 real time, 0 instant).
    table : the axis table the board reports and enforces.
    queue_depth : command queue slots.
    watchdog_s : host-silence timeout (0.5 s).
    sensor_model : ``model(board_state, t) -> {name: mN}``.
    faults : a :class:`FaultInjector` (or a spec string).
    seed : seeds boot ids and noise.
    """

    def __init__(self, path: str | None = None, *, time_scale: float = 1.0,
                 table: AxisTable = PROTOTYPE_AXES, queue_depth: int = 16,
                 watchdog_s: float = 0.5, sensor_model: SensorModel = no_sensors,
                 faults: FaultInjector | str | None = None, seed: int = 0,
                 control_fifo: bool = False):
        if time_scale < 0:
            raise HwInputError(f"--time-scale is {time_scale}, expected >= 0.")
        self.time_scale = float(time_scale)
        self.table = table
        self.queue_depth = int(queue_depth)
        self.watchdog_s = float(watchdog_s)
        self.sensor_model = sensor_model
        self.faults = faults if isinstance(faults, FaultInjector) else parse_fault_spec(faults)
        self._rng = random.Random(seed ^ 0x5EED)
        if path is None:
            n = _INSTANCES[os.getpid()]
            _INSTANCES[os.getpid()] += 1
            path = f"/tmp/jsnake-board-{os.getpid()}" + (f"-{n}" if n else "")
        self.path = path
        self._control_fifo = control_fifo
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = False
        self.log: list[dict] = []                  # executed-command log
        self.vac_log: list[dict] = []              # every vacuum switch and its cause
        self._evseq = 0                            # orders log and vac_log entries
        self.watchdog_trips: list[dict] = []       # {'last_rx': t, 'trip': t}
        self.resets: list[dict] = []
        self.rx_bad_frames = 0
        self._master = self._slave = -1
        self._boot(cold=True)

    # ---- lifecycle ------------------------------------------------------
    def start(self) -> str:
        """Open the pty, publish the symlink, start the firmware thread; returns the path."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        target = os.ttyname(self._slave)
        self._publish(target)
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"emulator:{self.path}",
                                        daemon=True)
        self._thread.start()
        return self.path

    def _publish(self, target: str) -> None:
        p = self.path
        if os.path.lexists(p):
            st = os.lstat(p)
            if not stat.S_ISLNK(st.st_mode):
                raise HwInputError(f"emulator port path {p} exists and is not a symlink; "
                                   "choose another --port path or remove the file.")
            os.unlink(p)
        os.symlink(target, p)
        if self._control_fifo:
            ctl = p + ".ctl"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(ctl)
            os.mkfifo(ctl)
            self._ctl = os.open(ctl, os.O_RDONLY | os.O_NONBLOCK)
            self._ctl_w = os.open(ctl, os.O_WRONLY | os.O_NONBLOCK)  # keep it open
            self._ctl_buf = b""

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the symlink."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        with contextlib.suppress(OSError):
            if os.path.islink(self.path):
                os.unlink(self.path)
        if self._control_fifo:
            for fd in (getattr(self, "_ctl", -1), getattr(self, "_ctl_w", -1)):
                with contextlib.suppress(OSError):
                    os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(self.path + ".ctl")

    def __enter__(self) -> Emulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- inspection (thread-safe) ------------------------------------------
    def snapshot(self) -> dict:
        """A consistent copy of the board state: positions (steps), positions_mm,
        jammed, target_jammed, homed, fault, boot_id, run_id, last_done_id,
        queue_len, executing (cmd_id or None)."""
        with self._lock:
            now = time.monotonic()
            self._watchdog(now)      # the board's timer does not wait for this thread
            pos = self._positions_now(now)
            return {
                "positions": dict(pos),
                "positions_mm": {a: self.table[a].to_mm(s) for a, s in pos.items()},
                "jammed": dict(self._jammed), "target_jammed": dict(self._vac_target),
                "homed": self._homed, "retained": self._retained, "fault": self._fault,
                "boot_id": self._boot_id, "run_id": self._run_id,
                "last_done_id": self._last_done, "next_id": self._next_id,
                "queue_len": len(self._queue),
                "executing": self._exec.cmd_id if self._exec else None,
                "moving": self._moving(now),
            }

    def _moving(self, now: float) -> bool:
        """True while some axis is actually travelling."""
        e = self._exec
        return bool(e and e.targets and max(e.t0, e.vent_until) <= now < e.t_end
                    and any(e.targets[a] != e.start[a] for a in e.targets))

    def executed(self, boot_id: int | None = None) -> list[dict]:
        """Completed commands (``event == 'done'``) in order."""
        with self._lock:
            return [e for e in self.log if e["event"] == "done"
                    and (boot_id is None or e["boot_id"] == boot_id)]

    def audit(self, schedule: list[Command], initial: MachineState | None = None) -> list[str]:
        """Check this emulator's logs against ``schedule`` (run from the state after Home):
        every step started until it completed exactly once, in order (a start aborted
        by a fault may be followed by a fresh start); final positions and vacuum states
        exact; no FJM released except by a Release/Home of the schedule, or by a
        host-internal restore of a release the schedule had commanded.  Returns the
        violations (empty if none)."""
        from .commands import check_schedule
        out: list[str] = []
        with self._lock:
            log, vac = list(self.log), list(self.vac_log)
            snap_pos, snap_jam = dict(self._pos), dict(self._vac_target)
        n = len(schedule)
        done = [e["tag"] for e in log if e["event"] == "done" and e["tag"] != P.NO_TAG]
        if done != list(range(n)):
            dup = sorted({t for t in done if done.count(t) > 1})
            miss = sorted(set(range(n)) - set(done))
            out.append(f"steps not completed exactly once in order: {len(done)} completions, "
                       f"repeated {dup[:10]}, missing {miss[:10]}")
        last: dict[int, str] = {}
        for e in log:
            t = e["tag"]
            if t == P.NO_TAG:
                continue
            prev = last.get(t)
            if e["event"] == "start" and prev in ("start", "done"):
                out.append(f"step {t} started again after '{prev}' (executed twice)")
            last[t] = e["event"]
        states = check_schedule(schedule, self.table, initial) if schedule else []
        if states:
            if snap_pos != states[-1].positions:
                out.append(f"final positions {snap_pos} != expected {states[-1].positions}")
            if snap_jam != states[-1].jammed:
                out.append(f"final vacuum {snap_jam} != expected {states[-1].jammed}")
        # releases: merge the two logs in event order (times may tie)
        sched_vac: dict[int, bool] = {}
        events = sorted([(e["seq"], 0, e) for e in log if e["event"] == "done"]
                        + [(v["seq"], 1, v) for v in vac], key=lambda x: x[0])
        for _, kind, e in events:
            if kind == 0:
                if e["tag"] != P.NO_TAG and e["tag"] < n:
                    c = schedule[e["tag"]]
                    if isinstance(c, (Jam, Release)):
                        sched_vac[c.fjm] = isinstance(c, Jam)
                    elif isinstance(c, Home):
                        sched_vac = dict.fromkeys(range(1, N_FJMS + 1), False)
                continue
            if e["jam"]:
                continue
            k, tag = e["fjm"], e["tag"]
            if e["cause"] != "command":
                out.append(f"FJM {k} released by {e['cause']}")
            elif tag != P.NO_TAG:
                c = schedule[tag] if tag < n else None
                if not (isinstance(c, Release) and c.fjm == k or isinstance(c, Home)):
                    out.append(f"FJM {k} released by step {tag} ({c}), which is no release")
            elif sched_vac.get(k, False):
                # an internal release when the schedule had it jammed: only the initial Home
                if any(x["tag"] != P.NO_TAG for x in log if x["seq"] < e["seq"]):
                    out.append(f"FJM {k} released by a host-internal command at t={e['t']:.6f}"
                               " while the schedule had it jammed")
        return out

    def board_state(self) -> dict:
        """The dict handed to the sensor model: positions_mm, jammed, t."""
        s = self.snapshot()
        return {"positions_mm": s["positions_mm"], "jammed": s["jammed"]}

    # ---- boot / reset --------------------------------------------------------
    def _boot(self, cold: bool) -> None:
        now = time.monotonic()
        old = getattr(self, "_boot_id", None)
        bid = self._rng.getrandbits(32)
        while bid == old or bid == 0:
            bid = self._rng.getrandbits(32)
        self._boot_id = bid
        self._boot_t = now
        if cold:
            self._pos = dict.fromkeys(AXES, 0)
            # bend reference (docs/protocol.md sec. 5); kept in backup SRAM on a reset
            self._bend_ref = BendRef()
            self._run_id = 0
            self._last_done = 0
            self._retained = False
        else:
            self._retained = True            # backup SRAM: positions, run id, last done
        self._homed = False
        self._next_id = self._last_done + 1
        self._queue: collections.deque = collections.deque()
        self._exec: _Exec | None = None
        self._fault = 0
        # safe state at boot: every FJM jams (switching takes vacuum_switch_s)
        self._jammed = dict.fromkeys(range(1, N_FJMS + 1), True) if cold else \
            dict(getattr(self, "_jammed", dict.fromkeys(range(1, N_FJMS + 1), True)))
        self._vac_target = dict.fromkeys(range(1, N_FJMS + 1), True)
        self._vac_done = {k: now + (0.0 if self._jammed[k] else self._vac_time())
                          for k in range(1, N_FJMS + 1)}
        if not cold:
            for k in self._jammed:
                if not self._jammed[k]:
                    self._evseq += 1
                    self.vac_log.append({"t": now, "fjm": k, "jam": True, "cause": "boot",
                                         "boot_id": bid, "tag": None, "cmd_id": None,
                                         "seq": self._evseq})
        self._planned = self._machine_state()
        self._armed = False
        self._last_rx = now
        self._busy_left = 0
        self._tx_seq = 0
        self._boot_until = now + (0.0 if cold else 0.02)
        self._decoder = P.FrameDecoder()
        self._reset_mid_move: float | None = None
        self._pending_reset_on_move = False
        self._link_down_until = 0.0
        self._held_tx: list[tuple[float, bytes]] = []   # (release time, frame)
        self._held_rx: list[tuple[float, bytes]] = []
        self._reorder_tx: bytes | None = None
        self._reorder_rx: bytes | None = None
        self._rx_buf = b""
        self._out = bytearray()

    def _vac_time(self) -> float:
        return self.table.vacuum_switch_s * self.time_scale

    def _machine_state(self) -> MachineState:
        # for interlocks a switching FJM counts as jammed (conservative)
        jam = {k: self._jammed[k] or self._vac_target[k] for k in self._jammed}
        return MachineState(dict(self._pos), jam, self._homed, self._bend_ref)

    def _do_reset(self, now: float) -> None:
        self._freeze(now, "aborted")
        self.resets.append({"t": now, "old_boot_id": self._boot_id})
        self._boot(cold=False)
        self.resets[-1]["new_boot_id"] = self._boot_id

    # ---- main loop ------------------------------------------------------
    def _run(self) -> None:
        while self._running:
            with self._lock:
                busy = bool(self._exec or self._queue or self._held_tx or self._held_rx)
            timeout = 0.0005 if busy else 0.002
            fds = [self._master] + ([self._ctl] if self._control_fifo else [])
            try:
                r, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                return
            data = b""
            if self._master in r:
                try:
                    data = os.read(self._master, 65536)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    if exc.errno == errno.EIO:
                        data = b""
                        time.sleep(0.001)
                    else:
                        return
            if self._control_fifo and self._ctl in r:
                self._read_control()
            with self._lock:
                now = time.monotonic()
                if data:
                    self._rx_bytes(data, now)
                self._service(now)
                self._flush_out()

    def _read_control(self) -> None:
        try:
            chunk = os.read(self._ctl, 4096)
        except BlockingIOError:
            return
        self._ctl_buf += chunk
        while b"\n" in self._ctl_buf:
            line, self._ctl_buf = self._ctl_buf.split(b"\n", 1)
            text = line.decode("utf-8", "replace").strip()
            for item in filter(None, (x.strip() for x in text.split(","))):
                kind, _, val = item.partition("=")
                try:
                    if kind == "disconnect" and val:
                        self.faults.inject(kind, seconds=float(val))
                    elif kind in FAULT_KINDS:
                        self.faults.inject(kind, count=int(val) if val else 1,
                                           **({"when": "now"} if kind == "reset" else {}))
                except ValueError:
                    pass

    # ---- link layer (with fault injection) ----------------------------------
    def _rx_bytes(self, data: bytes, now: float) -> None:
        if now < self._link_down_until or now < self._boot_until:
            return
        buf = self._rx_buf + data
        frames = buf.split(b"\x00")
        self._rx_buf = frames.pop()
        for fr in frames:
            if fr:
                self._rx_frame(fr + b"\x00", now)

    def _rx_frame(self, frame: bytes, now: float) -> None:
        if self.faults.rates.get("disconnect") or self.faults.pending():
            d = self.faults.want("disconnect")
            if d is not None:       # the cable is pulled: this frame and the next are lost
                self.faults.counts["disconnect"] += 1
                self._link_down_until = now + float(d.get("seconds", self.faults.disconnect_s))
                return
        f = self.faults.frame_fault("rx")
        if f is not None:
            kind = f["kind"]
            self.faults.counts[f"rx_{kind}"] += 1
            if kind == "drop":
                return
            if kind == "corrupt":
                frame = self._corrupt(frame)
            elif kind == "duplicate":
                self._deliver_rx(frame, now)
            elif kind == "reorder":
                if self._reorder_rx is None:
                    self._reorder_rx = frame
                    self._held_rx.append((now + 0.05, b""))  # flush marker
                    return
            elif kind == "delay":
                self._held_rx.append((now + f.get("seconds", self.faults.delay_s), frame))
                return
            elif kind == "noise":
                self._deliver_rx(self._noise(), now)
        self._deliver_rx(frame, now)
        if self._reorder_rx is not None and frame is not self._reorder_rx:
            held, self._reorder_rx = self._reorder_rx, None
            self._deliver_rx(held, now)

    def _deliver_rx(self, frame: bytes, now: float) -> None:
        for pkt in self._decoder.feed(frame):
            self._handle(pkt, now)
        self.rx_bad_frames = self._decoder.bad_frames

    def _corrupt(self, frame: bytes) -> bytes:
        rng = self.faults.rng()
        b = bytearray(frame)
        i = rng.randrange(max(1, len(b) - 1))
        b[i] ^= 1 << rng.randrange(8)
        if b[i] == 0:
            b[i] = 0x5A
        return bytes(b)

    def _noise(self) -> bytes:
        rng = self.faults.rng()
        return bytes(rng.randrange(256) for _ in range(self.faults.noise_bytes))

    def _send(self, ptype: int, body: bytes, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        frame = P.encode_packet(ptype, self._tx_seq, body)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        f = self.faults.frame_fault("tx")
        if f is not None:
            kind = f["kind"]
            self.faults.counts[f"tx_{kind}"] += 1
            if kind == "drop":
                return
            if kind == "corrupt":
                frame = self._corrupt(frame)
            elif kind == "duplicate":
                self._write(frame, now)
            elif kind == "reorder":
                if self._reorder_tx is None:
                    self._reorder_tx = frame
                    self._held_tx.append((now + 0.05, b""))
                    return
            elif kind == "delay":
                self._held_tx.append((now + f.get("seconds", self.faults.delay_s), frame))
                return
            elif kind == "noise":
                self._write(self._noise(), now)
        self._write(frame, now)
        if self._reorder_tx is not None and frame is not self._reorder_tx:
            held, self._reorder_tx = self._reorder_tx, None
            self._write(held, now)

    def _write(self, data: bytes, now: float) -> None:
        if now < self._link_down_until or self._master < 0:
            return
        self._out += data

    def _flush_out(self) -> None:
        if self._out and self._master >= 0:
            try:
                os.write(self._master, bytes(self._out))
            except (BlockingIOError, OSError):
                pass        # nobody reading: bytes are lost, like a UART
        self._out.clear()

    def _flush_held(self, now: float) -> None:
        keep = []
        for t, fr in self._held_tx:
            if t <= now:
                if fr:
                    self._write(fr, now)
                elif self._reorder_tx is not None:
                    held, self._reorder_tx = self._reorder_tx, None
                    self._write(held, now)
            else:
                keep.append((t, fr))
        self._held_tx = keep
        keep = []
        for t, fr in self._held_rx:
            if t <= now:
                if fr:
                    self._deliver_rx(fr, now)
                elif self._reorder_rx is not None:
                    held, self._reorder_rx = self._reorder_rx, None
                    self._deliver_rx(held, now)
            else:
                keep.append((t, fr))
        self._held_rx = keep

    # ---- message handling -------------------------------------------------
    def _handle(self, pkt: P.Packet, now: float) -> None:
        self._last_rx = now
        self._armed = True
        t = pkt.type
        if t == P.IDENTIFY_REQ:
            ident = P.Identity(P.PROTOCOL_VERSION, FIRMWARE_VERSION, self._boot_id,
                               self.queue_depth, round(self.watchdog_s * 1000),
                               self.time_scale, self.table)
            self._send(P.IDENTIFY, P.encode_identify(pkt.seq, ident), now)
        elif t == P.STATUS_REQ:
            self._send(P.STATUS, P.encode_status(self._status(pkt.seq, now)), now)
        elif t == P.HEARTBEAT:
            self._ack(pkt.seq, P.ACK_OK, 0, now)
        elif t == P.SENSORS_REQ:
            try:
                st = {"positions_mm": {a: self.table[a].to_mm(s)
                                       for a, s in self._positions_now(now).items()},
                      "jammed": dict(self._jammed)}
                readings = dict(self.sensor_model(st, now - self._boot_t))
            except Exception:  # a broken model must not kill the firmware loop
                readings = {}
            self._send(P.SENSORS, P.encode_sensors(pkt.seq, readings), now)
        elif t == P.BEGIN_RUN:
            self._begin_run(pkt, now)
        elif t == P.COMMAND:
            self._command(pkt, now)
        elif t in (P.STOP, P.ESTOP):
            self._stop(now, estop=(t == P.ESTOP))
            self._ack(pkt.seq, P.ACK_OK, 0, now)
        elif t == P.CLEAR_FAULT:
            self._fault = 0
            self._ack(pkt.seq, P.ACK_OK, 0, now)
        elif t == P.ACCEPT_POSITIONS:
            if self._homed or self._retained:
                self._homed = True
                self._planned = self._machine_state()
                self._ack(pkt.seq, P.ACK_OK, 0, now)
            else:
                self._nak(pkt.seq, "state", 0, "no retained positions to accept: home the "
                          "board", now)
        else:
            self._nak(pkt.seq, "unknown", 0, f"unknown message type 0x{t:02x}", now)

    def _ack(self, seq, code, cmd_id, now):
        free = self.queue_depth - len(self._queue)
        self._send(P.ACK, P.encode_ack(seq, code, cmd_id, max(0, free)), now)

    def _nak(self, seq, reason, cmd_id, text, now):
        self._send(P.NAK, P.encode_nak(seq, reason, cmd_id, self._next_id, text), now)

    def _begin_run(self, pkt, now):
        try:
            run_id, first = P.decode_begin_run(pkt.body)
        except struct.error:
            self._nak(pkt.seq, "malformed", 0, "BEGIN_RUN body must be 8 bytes", now)
            return
        if run_id == self._run_id and run_id != 0:
            self._ack(pkt.seq, P.ACK_OK, 0, now)
            return
        if self._exec or self._queue:
            self._nak(pkt.seq, "state", 0, "cannot begin a new run while commands are queued",
                      now)
            return
        self._run_id = run_id
        self._last_done = first - 1
        self._next_id = first
        self._ack(pkt.seq, P.ACK_OK, 0, now)

    def _command(self, pkt, now):
        try:
            cmd_id, tag, cmd = P.decode_command_body(pkt.body, self.table)
        except ProtocolError as exc:
            reason = "unknown" if str(exc) == "unknown" else "malformed"
            cid = struct.unpack_from("<I", pkt.body)[0] if len(pkt.body) >= 4 else 0
            self._nak(pkt.seq, reason, cid, f"{reason} command", now)
            return
        if self._run_id == 0:
            self._nak(pkt.seq, "no_run", cmd_id, "send BEGIN_RUN first", now)
            return
        if cmd_id < self._next_id:
            self._ack(pkt.seq, P.ACK_DUPLICATE, cmd_id, now)
            return
        if cmd_id > self._next_id:
            self._nak(pkt.seq, "gap", cmd_id, f"expected command id {self._next_id}", now)
            return
        if self._fault:
            self._nak(pkt.seq, "fault", cmd_id,
                      f"fault latched ({P.FAULT_NAMES.get(self._fault)}): clear it first", now)
            return
        if self._busy_left <= 0:
            f = self.faults.want("busy")
            if f is not None:
                self.faults.counts["busy"] += 1
                self._busy_left = int(f.get("burst", self.faults.busy_burst))
        if self._busy_left > 0:
            self._busy_left -= 1
            self._send(P.BUSY, P.encode_busy(pkt.seq, cmd_id, 5), now)
            return
        if len(self._queue) >= self.queue_depth:
            self._send(P.BUSY, P.encode_busy(pkt.seq, cmd_id, 20), now)
            return
        bad = check_command(self._planned, cmd, self.table)
        if bad is not None:
            self._nak(pkt.seq, bad[0], cmd_id, bad[1], now)
            return
        self._planned = apply_command(self._planned, cmd, self.table)
        self._queue.append((cmd_id, tag, cmd, now))
        self._next_id += 1
        self._ack(pkt.seq, P.ACK_OK, cmd_id, now)

    def _status(self, seq: int, now: float) -> P.Status:
        flags = (P.FLAG_HOMED if self._homed else 0) | (P.FLAG_RETAINED if self._retained else 0)
        if any(self._vac_target[k] != self._jammed[k] for k in self._jammed):
            flags |= P.FLAG_SWITCHING
        state = P.STATE_FAULT if self._fault else (
            P.STATE_RUNNING if (self._exec or self._queue) else P.STATE_IDLE)
        jm = sum(1 << (k - 1) for k, v in self._jammed.items() if v)
        tm = sum(1 << (k - 1) for k, v in self._vac_target.items() if v)
        pos = self._positions_now(now)
        return P.Status(seq, self._boot_id, state, flags, self._fault, self._run_id,
                        self._last_done, self._next_id, len(self._queue),
                        self._exec.cmd_id if self._exec else 0, jm, tm,
                        tuple(pos[a] for a in AXES),
                        int((now - self._boot_t) * 1000) & 0xFFFFFFFF)

    # ---- execution ------------------------------------------------------
    def _positions_now(self, now: float) -> dict[str, int]:
        e = self._exec
        if e is None or not e.targets:
            return self._pos
        if now >= e.t_end:
            frac = 1.0
        elif now <= max(e.t0, e.vent_until):
            frac = 0.0
        else:
            t0 = max(e.t0, e.vent_until)
            frac = (now - t0) / (e.t_end - t0) if e.t_end > t0 else 1.0
        out = dict(self._pos)
        for a, tgt in e.targets.items():
            d = tgt - e.start[a]
            step = d * frac
            out[a] = e.start[a] + (int(step + 0.5) if step >= 0 else -int(-step + 0.5))
        return out

    def _log(self, e: _Exec, event: str, now: float) -> None:
        self._evseq += 1
        self.log.append({"boot_id": self._boot_id, "run_id": self._run_id, "cmd_id": e.cmd_id,
                         "tag": e.tag, "op": e.cmd.to_json(), "event": event, "t": now,
                         "seq": self._evseq})

    def _freeze(self, now: float, event: str) -> None:
        """Stop the motors where they are (abort the executing command)."""
        e = self._exec
        if e is not None:
            self._pos = self._positions_now(now)
            self._log(e, event, now)
            self._exec = None
        self._queue.clear()
        self._next_id = self._last_done + 1
        self._reset_mid_move = None

    def _vac(self, k: int, jam: bool, now: float, cause: str, e: _Exec | None = None) -> None:
        self._vac_target[k] = jam
        self._vac_done[k] = now + self._vac_time()
        self._evseq += 1
        self.vac_log.append({"t": now, "fjm": k, "jam": jam, "cause": cause,
                             "boot_id": self._boot_id, "seq": self._evseq,
                             "tag": e.tag if e else None, "cmd_id": e.cmd_id if e else None})

    def _jam_all(self, now: float, cause: str) -> None:
        for k in self._jammed:
            if not self._vac_target[k]:
                self._vac(k, True, now, cause)
            elif not self._jammed[k] and self._vac_done[k] > now + self._vac_time():
                self._vac_done[k] = now + self._vac_time()

    def _stop(self, now: float, estop: bool) -> None:
        self._freeze(now, "aborted")
        if estop:
            self._jam_all(now, "estop")
            self._fault = P.FAULT_CODES["estop"]
        self._planned = self._machine_state()

    def _service(self, now: float) -> None:
        self._flush_held(now)
        self._vac_update(now)
        self._watchdog(now)
        # reset fault
        if self._reset_mid_move is not None and now >= self._reset_mid_move:
            self.faults.counts["reset"] += 1
            self._do_reset(self._reset_mid_move)
            return
        if self.faults.pending() and not self._pending_reset_on_move and \
                self._reset_mid_move is None:
            f = self.faults._take("reset")
            if f is not None:
                if f.get("when", "move") == "now":
                    self.faults.counts["reset"] += 1
                    self._do_reset(now)
                    return
                self._pending_reset_on_move = True
        self._exec_loop(now)

    def _vac_update(self, now: float) -> None:
        for k in self._jammed:
            if self._jammed[k] != self._vac_target[k] and now >= self._vac_done[k]:
                self._jammed[k] = self._vac_target[k]

    def _watchdog(self, now: float) -> None:
        """Trip at exactly last_rx + watchdog_s (a hardware timer), even if this thread
        runs late: commands due before that instant complete first."""
        if not self._armed or now - self._last_rx <= self.watchdog_s:
            return
        t = self._last_rx + self.watchdog_s
        self._vac_update(t)
        self._exec_loop(t)
        self._armed = False
        moving = self._moving(t)
        self._freeze(t, "aborted")
        self._jam_all(t, "watchdog")
        self._fault = P.FAULT_CODES["watchdog"]
        self._planned = self._machine_state()
        self.watchdog_trips.append({"last_rx": self._last_rx, "trip": t, "noticed": now,
                                    "was_moving": moving})

    def _exec_loop(self, now: float) -> None:
        """Finish and start queued commands up to time ``now``, each at its exact time."""
        t_free = -float("inf")
        for _ in range(64):          # several instantaneous commands per tick
            e = self._exec
            if e is not None:
                if now < e.t_end:
                    break
                self._finish(e, e.t_end)
                t_free = e.t_end
                continue
            if not self._queue or self._fault:
                break
            switching = [self._vac_done[k] for k in self._jammed
                         if self._jammed[k] != self._vac_target[k]]
            t_vac = max(switching, default=-float("inf"))
            if t_vac > now:
                break                 # wait for vacuum switching to finish
            self._vac_update(max(t_vac, t_free))
            cmd_id, tag, cmd, t_enq = self._queue.popleft()
            self._start(cmd_id, tag, cmd, max(t_enq, t_free, t_vac))
            if self._reset_mid_move is not None:
                break

    def _start(self, cmd_id: int, tag: int, cmd: Command, now: float) -> None:
        st = self._machine_state()
        bad = check_command(st, cmd, self.table)
        if bad is not None:
            # cannot happen if the queue was checked at accept time; be safe anyway
            e = _Exec(cmd_id, tag, cmd, now, now, dict(self._pos), {})
            self._exec = e
            self._log(e, "refused", now)
            self._exec = None
            self._stop(now, estop=True)
            self._fault = P.FAULT_CODES["interlock"]
            return
        # Home, Jam and Release move the bend reference (docs/protocol.md sec. 5)
        self._bend_ref = apply_command(st, cmd, self.table).ref
        scale = self.time_scale
        targets: dict[str, int] = {}
        vent_until = now
        if isinstance(cmd, (Jam, Release)):
            want = isinstance(cmd, Jam)
            dur = 0.0
            if self._vac_target[cmd.fjm] != want or self._jammed[cmd.fjm] != want:
                self._vac(cmd.fjm, want, now, "command",
                          _Exec(cmd_id, tag, cmd, now, now, {}, {}))
                dur = self._vac_time()
        elif isinstance(cmd, Dwell):
            dur = cmd.seconds * scale
        else:
            tgt, d = command_targets(cmd, st, self.table)
            targets = tgt
            dur = d * scale
            if isinstance(cmd, Home):
                if any(self._jammed.values()) or any(self._vac_target.values()):
                    for k in self._jammed:
                        self._vac(k, False, now, "command",
                                  _Exec(cmd_id, tag, cmd, now, now, {}, {}))
                    vent_until = now + self._vac_time()
                dur += vent_until - now
        e = _Exec(cmd_id, tag, cmd, now, now + dur, dict(self._pos), targets, vent_until)
        self._exec = e
        self._log(e, "start", now)
        if getattr(self, "_pending_reset_on_move", False) and targets and dur > 0:
            self._pending_reset_on_move = False
            self._reset_mid_move = max(vent_until, now) + 0.5 * (e.t_end - max(vent_until, now))
        elif targets and dur > 0 and self.faults.rates.get("reset"):
            if self.faults.rng().random() < self.faults.rates["reset"]:
                self._reset_mid_move = now + 0.5 * dur
        elif not targets and self.faults.rates.get("reset"):
            if self.faults.rng().random() < self.faults.rates["reset"]:
                self._reset_mid_move = now

    def _finish(self, e: _Exec, now: float) -> None:
        if e.targets:
            self._pos.update(e.targets)
        if isinstance(e.cmd, Home):
            self._homed = True
            self._retained = False
        self._exec = None
        self._last_done = e.cmd_id
        self._log(e, "done", now)
        self._send(P.DONE, P.encode_done(e.cmd_id, e.tag, P.DONE_COMPLETED, self._last_done), now)


def run_forever(emu: Emulator, out=None) -> None:
    """Start ``emu``, print its port, run until Ctrl-C (used by ``jsnake emulate``)."""
    import sys
    out = out or sys.stdout
    path = emu.start()
    print(path, file=out, flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
