"""The command vocabulary of the JammingSnake board, in physical units.

A *schedule* is a list of commands; the planner compiles plans into it
(``planner.schedule.compile_schedule``), the driver streams it to the board
(``hw.driver``), and the board (or ``hw.emulator``) executes it.  Units are
those of the files and of the wire's meaning: **mm, deg, s** (steps only on
the wire, see ``docs/protocol.md``).  This module imports only the standard
library.

Commands (all targets are ABSOLUTE axis positions, so a resent or resumed
command is idempotent):

=================  =========================================================
``Jam(fjm)``       vacuum on FJM k (1..4): it becomes rigid (~2 s).
``Release(fjm)``   vent FJM k: it becomes soft (~2 s).
``Move(axes, duration_s)``  synchronised straight-line move of several axes
                   to absolute targets (mm), all starting and ending together.
``TendonPull(tendon, length_mm)``  tendon k (1..4) to pull ``length_mm``
                   (> 0 shortens the tendon, < 0 pays it out) relative to
                   its homed, straight length.
``FjmExtend(fjm, length_mm)``  FJM k to insertion depth ``length_mm``.
``Dwell(seconds)`` wait.
``Home()``         vent every FJM, drive every axis to its home (0 mm).
=================  =========================================================

Axis names: ``base``, ``tendon1``..``tendon4``, ``fjm1``..``fjm4``; vacuum
actuators ``vac1``..``vac4`` (addressed through ``Jam``/``Release``).

Every command has ``to_json()``, ``describe()`` and ``validate()``; an
optional ``cycle`` (int) and ``note`` (str) annotate it for progress displays
and are never sent to the board.  :func:`check_schedule` runs the board's own
interlocks over a whole schedule (travel and speed limits, no motion of a
jammed FJM in the world, no head bend beyond the tendon-travel equivalent of
15 deg) so a bad schedule is rejected before anything moves.

The board-side interlock logic (:func:`check_command`, :func:`apply_command`)
lives here too, so that the emulator, the planner's ``check_interlocks`` and
the firmware spec (``docs/protocol.md``) agree by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from .errors import InterlockViolation, ScheduleError

# --------------------------------------------------------------------------
# Axes and the axis table
# --------------------------------------------------------------------------
N_TENDONS = 4
N_FJMS = 4
TENDON_AXES = tuple(f"tendon{k}" for k in range(1, N_TENDONS + 1))
FJM_AXES = tuple(f"fjm{k}" for k in range(1, N_FJMS + 1))
AXES: tuple[str, ...] = ("base", *TENDON_AXES, *FJM_AXES)
VACUUM: tuple[str, ...] = tuple(f"vac{k}" for k in range(1, N_FJMS + 1))

#: Prototype cap radius r (mm) and tendon outlet polar angle alpha (deg): see
#: docs/conventions.md ("Deriving r, alpha and beta"): r = 6 mm / sin(7.5 deg).
PROTOTYPE_CAP_RADIUS_MM = 6.0 / math.sin(math.radians(7.5))
PROTOTYPE_TENDON_POLAR_DEG = 7.5


def axis_kind(name: str) -> str:
    """'base', 'tendon' or 'fjm' for an axis name (ValueError otherwise)."""
    if name == "base":
        return "base"
    if name in TENDON_AXES:
        return "tendon"
    if name in FJM_AXES:
        return "fjm"
    raise ValueError(f"unknown axis {name!r}")


@dataclass(frozen=True)
class AxisSpec:
    """One stepper axis.

    name : axis name (``base``, ``tendon1``.., ``fjm1``..).
    min_mm, max_mm : travel limits, mm (absolute positions; home is 0 mm).
    max_speed_mm_s : speed limit, mm/s.
    steps_per_mm : stepper resolution (micro-steps per mm) used on the wire.
    """

    name: str
    min_mm: float
    max_mm: float
    max_speed_mm_s: float
    steps_per_mm: float

    @property
    def kind(self) -> str:
        return axis_kind(self.name)

    def to_steps(self, mm: float) -> int:
        """mm -> integer micro-steps (round half away from zero)."""
        x = mm * self.steps_per_mm
        return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))

    def to_mm(self, steps: int) -> float:
        """micro-steps -> mm."""
        return steps / self.steps_per_mm

    @property
    def min_steps(self) -> int:
        return math.ceil(self.min_mm * self.steps_per_mm - 1e-9)

    @property
    def max_steps(self) -> int:
        return math.floor(self.max_mm * self.steps_per_mm + 1e-9)

    def to_json(self) -> dict:
        return {"name": self.name, "min_mm": self.min_mm, "max_mm": self.max_mm,
                "max_speed_mm_s": self.max_speed_mm_s, "steps_per_mm": self.steps_per_mm}


def _default_axes() -> tuple[AxisSpec, ...]:
    # Prototype guesses (the paper gives no numbers): tendons on a 20 mm
    # stepper + lead screw (2.5 um micro-steps, a few mm of travel: enough to
    # pull 0.79 mm and pay out 2.35 mm for a 15 deg head bend, with margin);
    # FJMs on 28 mm steppers (up to ~200 mm insertion); base ~300 mm.
    axes = [AxisSpec("base", 0.0, 300.0, 10.0, 200.0)]
    axes += [AxisSpec(a, -4.0, 2.0, 5.0, 400.0) for a in TENDON_AXES]
    axes += [AxisSpec(a, 0.0, 200.0, 20.0, 200.0) for a in FJM_AXES]
    return tuple(axes)


@dataclass(frozen=True)
class AxisTable:
    """What the board knows about the robot (sent in its IDENTIFY reply).

    axes : one :class:`AxisSpec` per axis, in :data:`AXES` order.
    vacuum_switch_s : time for a jam or release to complete, s (~2 s, paper Sec. VI).
    cap_radius_mm : spherical cap radius r of the segment ends, mm.
    tendon_polar_deg : polar angle alpha of the tendon outlets on the cap, deg.
    tendon_azimuths_deg : azimuth of tendon k's channel in the segment frame, deg.
    bend_limit_deg : the largest head-joint bend the tendons may command (15 deg).
    steer_joints : the most (equally bent) free head joints the tendons may steer
        at once (1 on the prototype: "tendons are used solely to bend the tip").  The
        board divides the pulls since the last bend reference by the joints freed
        since then (base advance / segment length), capped by this number
        (:func:`steered_joints`, docs/protocol.md section 5).
    segment_length_mm : pole-to-pole segment length L, mm (counts freed joints).
    """

    axes: tuple[AxisSpec, ...] = field(default_factory=_default_axes)
    vacuum_switch_s: float = 2.0
    cap_radius_mm: float = PROTOTYPE_CAP_RADIUS_MM
    tendon_polar_deg: float = PROTOTYPE_TENDON_POLAR_DEG
    tendon_azimuths_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    bend_limit_deg: float = 15.0
    steer_joints: int = 1
    segment_length_mm: float = 15.0

    def __post_init__(self):
        names = tuple(a.name for a in self.axes)
        if names != AXES:
            raise ValueError(f"axis table must list axes {AXES}, got {names}")
        for a in self.axes:
            if not (a.min_mm <= 0.0 <= a.max_mm) or a.max_speed_mm_s <= 0 or a.steps_per_mm <= 0:
                raise ValueError(f"axis {a.name}: need min <= 0 <= max, speed > 0, steps > 0")
        if len(self.tendon_azimuths_deg) != N_TENDONS:
            raise ValueError("tendon_azimuths_deg needs one azimuth per tendon")
        if not 0 < self.bend_limit_deg <= 30 or self.steer_joints < 1:
            raise ValueError("bend_limit_deg must be in (0, 30] and steer_joints >= 1")
        if not self.segment_length_mm > 0:
            raise ValueError("segment_length_mm must be > 0")

    def __getitem__(self, name: str) -> AxisSpec:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    def to_json(self) -> dict:
        return {"axes": [a.to_json() for a in self.axes],
                "vacuum_switch_s": self.vacuum_switch_s,
                "cap_radius_mm": self.cap_radius_mm,
                "tendon_polar_deg": self.tendon_polar_deg,
                "tendon_azimuths_deg": list(self.tendon_azimuths_deg),
                "bend_limit_deg": self.bend_limit_deg,
                "steer_joints": self.steer_joints,
                "segment_length_mm": self.segment_length_mm}

    @classmethod
    def from_json(cls, obj: dict) -> AxisTable:
        try:
            axes = tuple(AxisSpec(str(a["name"]), float(a["min_mm"]), float(a["max_mm"]),
                                  float(a["max_speed_mm_s"]), float(a["steps_per_mm"]))
                         for a in obj["axes"])
            return cls(axes=axes, vacuum_switch_s=float(obj["vacuum_switch_s"]),
                       cap_radius_mm=float(obj["cap_radius_mm"]),
                       tendon_polar_deg=float(obj["tendon_polar_deg"]),
                       tendon_azimuths_deg=tuple(float(x) for x in obj["tendon_azimuths_deg"]),
                       bend_limit_deg=float(obj["bend_limit_deg"]),
                       steer_joints=int(obj["steer_joints"]),
                       segment_length_mm=float(obj.get("segment_length_mm", 15.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ScheduleError(f"axis table is malformed: {exc}", field="axis_table") from exc

    def with_speed_scale(self, factor: float) -> AxisTable:
        """A copy with every max speed multiplied by ``factor`` (fast emulators in tests)."""
        return replace(self, axes=tuple(replace(a, max_speed_mm_s=a.max_speed_mm_s * factor)
                                        for a in self.axes))


PROTOTYPE_AXES = AxisTable()


# --------------------------------------------------------------------------
# Tendon geometry (eq. 1 of the paper, closed form)
# --------------------------------------------------------------------------
def tendon_passage_mm(bend_deg: float, twist_deg: float, table: AxisTable = PROTOTYPE_AXES
                      ) -> float:
    """Passage length of a tendon across one joint, mm (paper eq. 1 with psi = alpha).

    l = 2r(1 - cos(alpha)/cos(phi) cos(phi - theta/2)), phi = atan(tan(alpha) cos(dgamma)),
    which simplifies exactly to 2r(1 - cos(alpha) cos(theta/2) - sin(alpha) sin(theta/2)
    cos(dgamma)).  ``twist_deg`` = dgamma = channel azimuth - bend direction.
    """
    r, a = table.cap_radius_mm, math.radians(table.tendon_polar_deg)
    h = 0.5 * math.radians(bend_deg)
    return 2 * r * (1 - math.cos(a) * math.cos(h)
                    - math.sin(a) * math.sin(h) * math.cos(math.radians(twist_deg)))


def tendon_pulls_for_bend(bend_deg: float, direction_deg: float,
                          table: AxisTable = PROTOTYPE_AXES, joints: int | None = None
                          ) -> dict[str, float]:
    """Tendon axis targets (mm) that bend ``joints`` free head joints by ``bend_deg``
    towards ``direction_deg`` (segment frame azimuth, docs/conventions.md).

    pull_k = joints * (l(0) - l(bend, azimuth_k - direction)); > 0 on the inner side
    (the tendon shortens), < 0 elsewhere (paid out).  ``joints`` defaults to
    ``table.steer_joints``.
    """
    m = table.steer_joints if joints is None else int(joints)
    l0 = tendon_passage_mm(0.0, 0.0, table)
    return {ax: m * (l0 - tendon_passage_mm(bend_deg, az - direction_deg, table))
            for ax, az in zip(TENDON_AXES, table.tendon_azimuths_deg, strict=True)}


def _min_bend_norm(cons: list[tuple[float, float, float]], sa: float, ca: float) -> float:
    """Exact min |v| over {v : g_k(v) >= Q_k for every (ux, uy, Q_k) in ``cons``}, where
    g_k(v) = sin(alpha) u_k.v - cos(alpha)(1 - sqrt(1 - |v|^2)) (eq. 1 per 2r, concave);
    ``inf`` if the set is empty.  v = sin(theta/2)(cos gamma, sin gamma).

    The set is convex, so its min-norm point has one or two active constraints (KKT in
    2D): candidates are the origin, each tendon's own min-norm point (on its axis:
    theta/2 = alpha - acos(Q + cos alpha)), and the intersections of two boundaries
    (all g_k share the nonlinear term, so g_i = Q_i, g_j = Q_j meet on the line
    sin(alpha)(u_i - u_j).v = Q_i - Q_j: a quadratic).  Closed form, no search.
    """
    def g(ux, uy, x, y):
        ss = x * x + y * y
        return sa * (ux * x + uy * y) - ca * (1.0 - math.sqrt(max(0.0, 1.0 - ss)))

    def ok(x, y):
        return x * x + y * y <= 1.0 + 1e-15 and all(
            g(ux, uy, x, y) >= q - 1e-13 for ux, uy, q in cons)

    cands: list[tuple[float, float]] = [(0.0, 0.0)]
    for ux, uy, q in cons:
        c = q + ca
        if q > 0 and c <= 1.0 + 1e-15:
            h = math.asin(sa) - math.acos(min(1.0, c))          # alpha - acos(Q + cos alpha)
            cands.append((math.sin(h) * ux, math.sin(h) * uy))
    for i in range(len(cons)):
        for j in range(i + 1, len(cons)):
            (uix, uiy, qi), (ujx, ujy, qj) = cons[i], cons[j]
            nx, ny = uix - ujx, uiy - ujy
            nn = nx * nx + ny * ny
            if nn < 1e-24:
                continue
            k0 = (qi - qj) / (sa * nn)
            x0, y0 = k0 * nx, k0 * ny
            ex, ey = -ny / math.sqrt(nn), nx / math.sqrt(nn)
            r0 = qi + ca - sa * (uix * x0 + uiy * y0)           # R(t) = r0 - b t
            b = sa * (uix * ex + uiy * ey)
            A = ca * ca + b * b
            B = -2.0 * r0 * b
            C = r0 * r0 - ca * ca * (1.0 - x0 * x0 - y0 * y0)
            disc = B * B - 4 * A * C
            if disc < 0:
                if disc < -1e-18:
                    continue
                disc = 0.0
            for t in ((-B - math.sqrt(disc)) / (2 * A), (-B + math.sqrt(disc)) / (2 * A)):
                if r0 - b * t >= -1e-15:
                    cands.append((x0 + t * ex, y0 + t * ey))
    best = math.inf
    for x, y in cands:
        if ok(x, y):
            best = min(best, math.hypot(x, y))
    return best


def _bend_constraints(pulls_mm: dict[str, float], table: AxisTable, joints: int,
                      tol_mm: float, shift_mm: float = 0.0) -> list[tuple[float, float, float]]:
    """(u_x, u_y, Q_k) per pulled tendon: Q_k = ((p_k - tol)/joints + shift) / (2r) for
    the tendons with p_k > tol (the others are slack within ``tol``)."""
    r = table.cap_radius_mm
    out = []
    for ax, az in zip(TENDON_AXES, table.tendon_azimuths_deg, strict=True):
        p = float(pulls_mm.get(ax, 0.0))
        if p > tol_mm:
            out.append((math.cos(math.radians(az)), math.sin(math.radians(az)),
                        ((p - tol_mm) / joints + shift_mm) / (2 * r)))
    return out


def implied_bend_deg(pulls_mm: dict[str, float], table: AxisTable = PROTOTYPE_AXES,
                     tol_mm: float = 1e-6, joints: int = 1) -> float:
    """Smallest bend (deg) of ``joints`` equally bent free joints that makes every
    pulled tendon taut: min theta such that some direction gamma has
    f_k(theta, gamma) >= (p_k - tol_mm) / joints for every tendon with p_k > tol_mm
    (eq. 1 closed form, docs/protocol.md section 5).  Exact (no search): the set of
    bend vectors v = sin(theta/2)(cos gamma, sin gamma) meeting the pulls is convex, so
    its min-norm point is found in closed form (:func:`_min_bend_norm`); the answer is
    the smallest-magnitude bend even where eq. 1 is not monotone in theta (an off-axis
    tendon shortens most at tan(theta/2) = tan(alpha) cos(dgamma)).  ``inf`` if the
    pulls contradict each other (no bend can make them all taut).

    pulls_mm : tendon axis -> pull in mm (> 0 shortens) over the ``joints`` joints.
    """
    a = math.radians(table.tendon_polar_deg)
    d = _min_bend_norm(_bend_constraints(pulls_mm, table, max(1, int(joints)), tol_mm),
                       math.sin(a), math.cos(a))
    if not math.isfinite(d):
        return math.inf
    return math.degrees(2 * math.asin(min(1.0, d)))


def bend_allowed(pulls_mm: dict[str, float], table: AxisTable = PROTOTYPE_AXES,
                 joints: int = 1, tol_mm: float = 0.0) -> bool:
    """True iff the pulls (mm over ``joints`` joints) are reachable with every joint
    bent at most ``table.bend_limit_deg``: exact min-norm bend of
    :func:`implied_bend_deg` compared with sin(limit/2) to 1e-12 (relative)."""
    a = math.radians(table.tendon_polar_deg)
    d = _min_bend_norm(_bend_constraints(pulls_mm, table, max(1, int(joints)), tol_mm),
                       math.sin(a), math.cos(a))
    return d <= math.sin(0.5 * math.radians(table.bend_limit_deg)) * (1 + 1e-12)


def tendon_bend_margin_mm(pulls_mm: dict[str, float], table: AxisTable = PROTOTYPE_AXES,
                          limit_deg: float | None = None, iters: int = 60,
                          joints: int = 1) -> float:
    """How far (mm of pull per joint) the pulls are inside the bend limit: the largest
    mu with max over |v| <= sin(limit/2) of min_k (f_k(v) - p_k/joints) >= mu, over the
    pulled tendons (p_k > 0); >= 0 safe, < 0 needs a bend beyond the limit.  Bisection
    on mu with the exact min-norm test, ``iters`` halvings of a 2r-wide bracket
    (60: below 1e-12 mm).  ``inf`` if no tendon is pulled."""
    lim = table.bend_limit_deg if limit_deg is None else limit_deg
    r, a = table.cap_radius_mm, math.radians(table.tendon_polar_deg)
    sa, ca = math.sin(a), math.cos(a)
    S = math.sin(0.5 * math.radians(lim))
    if not any(float(pulls_mm.get(ax, 0.0)) > 0 for ax in TENDON_AXES):
        return math.inf
    m = max(1, int(joints))

    def fits(mu):
        return _min_bend_norm(_bend_constraints(pulls_mm, table, m, 0.0, mu), sa, ca) <= S
    lo, hi = -4 * r, 4 * r
    if not fits(lo):
        return -math.inf
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo


#: Numerical slack of the board's bend test on every relative pull, mm (on top of the
#: micro-step rounding): docs/protocol.md section 5.
BEND_TOL_MM = 1e-6


def bend_tolerance_mm(table: AxisTable) -> float:
    """Tolerance on a relative tendon pull, mm: one micro-step (the pull and its
    reference are each rounded to steps) plus :data:`BEND_TOL_MM`."""
    return 1.0 / min(table[a].steps_per_mm for a in TENDON_AXES) + BEND_TOL_MM


def steered_joints(state: MachineState, base_steps: int, table: AxisTable) -> int:
    """Head joints the tendons steer now: the base advance since the bend reference
    (last re-referencing Jam or Home) in whole segments, at least 1 and at most
    ``table.steer_joints`` (docs/protocol.md section 5)."""
    spm = table["base"].steps_per_mm
    adv_mm = (base_steps - state.base_ref) / spm
    n = math.floor((adv_mm + 1.0 / spm) / table.segment_length_mm)   # one step of rounding
    return max(1, min(table.steer_joints, n))


def relative_pulls_mm(state: MachineState, targets: dict[str, int], table: AxisTable
                      ) -> dict[str, float]:
    """Tendon pulls (mm) of ``targets`` (axis -> steps; missing tendons stay) relative
    to the bend reference ``state.tendon_ref``."""
    return {a: (targets.get(a, state.positions[a]) - state.tendon_ref[a]) / table[a].steps_per_mm
            for a in TENDON_AXES}


# --------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------
def _num(v: Any, where: str, *, lo: float | None = None, hi: float | None = None,
         what: str = "a finite number") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScheduleError(f"{where} is {v!r}, expected {what}.", field=where)
    v = float(v)
    if lo is not None and v < lo or hi is not None and v > hi:
        rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise ScheduleError(f"{where} is {v:g}, expected {what} in {rng}.", field=where)
    return v


def _index(v: Any, where: str, count: int, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= count:
        raise ScheduleError(f"{where} is {v!r}, expected the {name} number 1..{count}.",
                            field=where)
    return int(v)


@dataclass(frozen=True)
class Command:
    """Base class.  ``cycle`` and ``note`` are annotations (not sent to the board)."""

    OP = ""

    def to_json(self) -> dict:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def validate(self, where: str = "command") -> None:
        """Static checks of the fields (types, ranges); raises :class:`ScheduleError`."""

    def _meta(self, d: dict) -> dict:
        if self.cycle is not None:
            d["cycle"] = self.cycle
        if self.note:
            d["note"] = self.note
        return d


@dataclass(frozen=True)
class Jam(Command):
    """Jam (vacuum on) FJM ``fjm`` (1..4): it becomes rigid; takes ~2 s."""

    fjm: int
    cycle: int | None = None
    note: str = ""
    OP = "jam"

    def validate(self, where="command"):
        _index(self.fjm, f"{where}.fjm", N_FJMS, "FJM")

    def to_json(self):
        return self._meta({"op": self.OP, "fjm": self.fjm})

    def describe(self):
        return f"jam FJM {self.fjm} (vacuum on, rigid)"


@dataclass(frozen=True)
class Release(Command):
    """Release (vent) FJM ``fjm`` (1..4): it becomes soft; takes ~2 s."""

    fjm: int
    cycle: int | None = None
    note: str = ""
    OP = "release"

    def validate(self, where="command"):
        _index(self.fjm, f"{where}.fjm", N_FJMS, "FJM")

    def to_json(self):
        return self._meta({"op": self.OP, "fjm": self.fjm})

    def describe(self):
        return f"release FJM {self.fjm} (vent, soft)"


@dataclass(frozen=True)
class Move(Command):
    """Synchronised straight-line move: every axis in ``axes`` (name -> absolute
    target, mm) starts together and arrives together after ``duration_s`` s.
    ``duration_s`` must respect every axis' speed limit (0 for a no-op move)."""

    axes: dict[str, float]
    duration_s: float
    cycle: int | None = None
    note: str = ""
    OP = "move"

    def __hash__(self):
        return hash((self.OP, tuple(sorted(self.axes.items())), self.duration_s))

    def validate(self, where="command"):
        if not isinstance(self.axes, dict) or not self.axes:
            raise ScheduleError(f"{where}.axes must be a non-empty object of axis -> target mm "
                                f"(axes: {', '.join(AXES)}).", field=f"{where}.axes")
        for k, v in self.axes.items():
            if k not in AXES:
                raise ScheduleError(f"{where}.axes.{k}: unknown axis; known axes: "
                                    f"{', '.join(AXES)}.", field=f"{where}.axes.{k}")
            _num(v, f"{where}.axes.{k}", what="a finite target position in mm")
        _num(self.duration_s, f"{where}.duration_s", lo=0.0, hi=3600.0,
             what="a duration in seconds")

    def to_json(self):
        return self._meta({"op": self.OP, "axes": {k: self.axes[k] for k in AXES
                                                    if k in self.axes},
                           "duration_s": self.duration_s})

    def describe(self):
        parts = ", ".join(f"{k} -> {self.axes[k]:.3f} mm" for k in AXES if k in self.axes)
        return f"move {parts} in {self.duration_s:.3f} s"


@dataclass(frozen=True)
class TendonPull(Command):
    """Tendon ``tendon`` (1..4) to absolute pull ``length_mm`` (> 0 shortens, < 0 pays
    out, 0 = homed straight length).  ``duration_s`` None: at the axis speed limit."""

    tendon: int
    length_mm: float
    duration_s: float | None = None
    cycle: int | None = None
    note: str = ""
    OP = "tendon_pull"

    @property
    def axis(self) -> str:
        return f"tendon{self.tendon}"

    def validate(self, where="command"):
        _index(self.tendon, f"{where}.tendon", N_TENDONS, "tendon")
        _num(self.length_mm, f"{where}.length_mm", what="a finite pull in mm")
        if self.duration_s is not None:
            _num(self.duration_s, f"{where}.duration_s", lo=0.0, hi=3600.0,
                 what="a duration in seconds")

    def to_json(self):
        d = {"op": self.OP, "tendon": self.tendon, "length_mm": self.length_mm}
        if self.duration_s is not None:
            d["duration_s"] = self.duration_s
        return self._meta(d)

    def describe(self):
        how = "shorten" if self.length_mm > 0 else "pay out" if self.length_mm < 0 else "relax"
        return f"tendon {self.tendon} to {self.length_mm:+.3f} mm ({how})"


@dataclass(frozen=True)
class FjmExtend(Command):
    """FJM ``fjm`` (1..4) to absolute insertion depth ``length_mm`` (must be released).
    ``duration_s`` None: at the axis speed limit."""

    fjm: int
    length_mm: float
    duration_s: float | None = None
    cycle: int | None = None
    note: str = ""
    OP = "fjm_extend"

    @property
    def axis(self) -> str:
        return f"fjm{self.fjm}"

    def validate(self, where="command"):
        _index(self.fjm, f"{where}.fjm", N_FJMS, "FJM")
        _num(self.length_mm, f"{where}.length_mm", what="a finite depth in mm")
        if self.duration_s is not None:
            _num(self.duration_s, f"{where}.duration_s", lo=0.0, hi=3600.0,
                 what="a duration in seconds")

    def to_json(self):
        d = {"op": self.OP, "fjm": self.fjm, "length_mm": self.length_mm}
        if self.duration_s is not None:
            d["duration_s"] = self.duration_s
        return self._meta(d)

    def describe(self):
        return f"FJM {self.fjm} to depth {self.length_mm:.3f} mm"


@dataclass(frozen=True)
class Dwell(Command):
    """Wait ``seconds`` s (0..3600)."""

    seconds: float
    cycle: int | None = None
    note: str = ""
    OP = "dwell"

    def validate(self, where="command"):
        _num(self.seconds, f"{where}.seconds", lo=0.0, hi=3600.0, what="a duration in seconds")

    def to_json(self):
        return self._meta({"op": self.OP, "seconds": self.seconds})

    def describe(self):
        return f"dwell {self.seconds:.3f} s"


@dataclass(frozen=True)
class Home(Command):
    """Vent every FJM, then drive every axis to its home (0 mm)."""

    cycle: int | None = None
    note: str = ""
    OP = "home"

    def to_json(self):
        return self._meta({"op": self.OP})

    def describe(self):
        return "home (vent all FJMs, every axis to 0 mm)"


COMMAND_TYPES: dict[str, type[Command]] = {
    c.OP: c for c in (Jam, Release, Move, TendonPull, FjmExtend, Dwell, Home)}
_FIELDS = {
    "jam": {"fjm"}, "release": {"fjm"}, "move": {"axes", "duration_s"},
    "tendon_pull": {"tendon", "length_mm", "duration_s?"},
    "fjm_extend": {"fjm", "length_mm", "duration_s?"}, "dwell": {"seconds"}, "home": set(),
}


def command_from_json(obj: Any, where: str = "command") -> Command:
    """Parse one command dict (``{"op": ..., ...}``) and validate it."""
    if not isinstance(obj, dict):
        raise ScheduleError(f"{where} is {type(obj).__name__}, expected an object with an "
                            f"'op' field ({', '.join(COMMAND_TYPES)}).", field=where)
    op = obj.get("op")
    if op not in COMMAND_TYPES:
        raise ScheduleError(f"{where}.op is {op!r}, expected one of "
                            f"{', '.join(COMMAND_TYPES)}.", field=f"{where}.op")
    spec = _FIELDS[op]
    required = {f for f in spec if not f.endswith("?")}
    allowed = {f.rstrip("?") for f in spec} | {"op", "cycle", "note"}
    for k in obj:
        if k not in allowed:
            raise ScheduleError(f"{where}.{k}: unknown field for op '{op}' (allowed: "
                                f"{', '.join(sorted(allowed))}).", field=f"{where}.{k}")
    for k in required:
        if k not in obj:
            raise ScheduleError(f"{where}.{k} is missing (op '{op}' needs "
                                f"{', '.join(sorted(required))}).", field=f"{where}.{k}")
    kwargs = {k: v for k, v in obj.items() if k != "op"}
    if "cycle" in kwargs and kwargs["cycle"] is not None:
        c = kwargs["cycle"]
        if isinstance(c, bool) or not isinstance(c, int) or c < 0:
            raise ScheduleError(f"{where}.cycle is {c!r}, expected an integer >= 0.",
                                field=f"{where}.cycle")
    if "note" in kwargs and not isinstance(kwargs["note"], str):
        raise ScheduleError(f"{where}.note must be a string.", field=f"{where}.note")
    if op == "move" and isinstance(kwargs.get("axes"), dict):
        kwargs["axes"] = dict(kwargs["axes"])
    for k in ("length_mm", "duration_s", "seconds"):
        if isinstance(kwargs.get(k), int) and not isinstance(kwargs.get(k), bool):
            kwargs[k] = float(kwargs[k])
    cmd = COMMAND_TYPES[op](**kwargs)
    cmd.validate(where)
    return cmd


def schedule_to_json(schedule: list[Command]) -> list[dict]:
    """A schedule as a JSON-ready list of command dicts (mm, deg, s)."""
    return [c.to_json() for c in schedule]


def schedule_from_json(obj: Any, where: str = "schedule") -> list[Command]:
    """Parse and validate a schedule: a list of command dicts, or a plan dict whose
    ``"schedule"`` key holds that list.  Raises :class:`ScheduleError` naming the
    field (e.g. ``schedule[3].axes.fjm5``)."""
    if isinstance(obj, dict):
        if "schedule" not in obj:
            raise ScheduleError(f"{where}: the object has no 'schedule' key (a plan file "
                                "keeps its command list there).", field=where)
        obj = obj["schedule"]
    if not isinstance(obj, list):
        kind = {dict: "an object", str: "a string", bool: "a boolean", int: "a number",
                float: "a number", type(None): "null"}.get(type(obj), type(obj).__name__)
        raise ScheduleError(f"field '{where}' is {kind}, expected a list of commands "
                            "(e.g. [{\"op\": \"home\"}, ...]); 'jsnake plan' writes it as a "
                            "JSON array.", field=where)
    return [command_from_json(c, f"{where}[{i}]") for i, c in enumerate(obj)]


# --------------------------------------------------------------------------
# Board state and interlocks (shared by the emulator and the planner's checks)
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class BendRef:
    """A bend reference (docs/protocol.md sec. 5): the tendon positions ``tendons``
    (steps, TENDON_AXES order) and base position ``base`` (steps) when a Jam fixed the
    head shape; ``tip_mm`` the world tip (base + depth, mm) of the FJM that jammed;
    ``anchors`` the jammed FJMs that reach that tip (within L/2) and so hold it;
    ``prev`` the older reference to fall back to when no anchor is left (None: the
    root, set by Home or boot, which needs no anchor)."""

    tendons: tuple[int, ...] = (0,) * N_TENDONS
    base: int = 0
    tip_mm: float = 0.0
    anchors: frozenset = frozenset()
    prev: BendRef | None = None

    def without(self, fjm: int) -> BendRef:
        """The reference after FJM ``fjm`` is released: it leaves every anchor set;
        references left without an anchor are dropped (the root stays)."""
        if self.prev is None:
            return self
        prev = self.prev.without(fjm)
        anchors = self.anchors - {fjm}
        if not anchors:
            return prev
        return replace(self, anchors=anchors, prev=prev)


@dataclass
class MachineState:
    """What the board knows: step positions, which FJMs are jammed, homed flag, and
    the bend reference ``ref`` (:class:`BendRef`: the held head shape; later pulls
    bend only the joints freed since, docs/protocol.md sec. 5)."""

    positions: dict[str, int] = field(default_factory=lambda: dict.fromkeys(AXES, 0))
    jammed: dict[int, bool] = field(default_factory=lambda: dict.fromkeys(
        range(1, N_FJMS + 1), False))
    homed: bool = True
    ref: BendRef = field(default_factory=BendRef)

    @property
    def tendon_ref(self) -> dict[str, int]:
        """Tendon positions (steps) of the current bend reference."""
        return dict(zip(TENDON_AXES, self.ref.tendons, strict=True))

    @property
    def base_ref(self) -> int:
        """Base position (steps) of the current bend reference."""
        return self.ref.base

    def copy(self) -> MachineState:
        return MachineState(dict(self.positions), dict(self.jammed), self.homed, self.ref)

    def positions_mm(self, table: AxisTable) -> dict[str, float]:
        return {a: table[a].to_mm(s) for a, s in self.positions.items()}


def command_targets(cmd: Command, state: MachineState, table: AxisTable
                    ) -> tuple[dict[str, int], float] | None:
    """For a motion command: (axis -> target steps, duration s), duration from the
    speed limits when the command gives none.  None for non-motion commands."""
    if isinstance(cmd, Move):
        tgt = {a: table[a].to_steps(v) for a, v in cmd.axes.items()}
        dur = cmd.duration_s
    elif isinstance(cmd, (TendonPull, FjmExtend)):
        tgt = {cmd.axis: table[cmd.axis].to_steps(cmd.length_mm)}
        dur = cmd.duration_s
    elif isinstance(cmd, Home):
        tgt = dict.fromkeys(AXES, 0)
        dur = None
    else:
        return None
    if dur is None:
        dur = max((abs(tgt[a] - state.positions[a]) / table[a].steps_per_mm
                   / table[a].max_speed_mm_s for a in tgt), default=0.0)
    return tgt, dur


def check_command(state: MachineState, cmd: Command, table: AxisTable = PROTOTYPE_AXES
                  ) -> tuple[str, str] | None:
    """The board's interlocks for ``cmd`` in ``state``: None if allowed, else
    (reason, message) with reason one of 'not_homed', 'range', 'speed', 'jammed',
    'bend'.  ``state`` is not modified."""
    if isinstance(cmd, (Jam, Release, Dwell)):
        return None
    tt = command_targets(cmd, state, table)
    assert tt is not None
    tgt, dur = tt
    if isinstance(cmd, Home):
        return None  # vents every FJM first, so nothing jammed moves
    if not state.homed:
        return ("not_homed", "the board is not homed (after a reset): home it or accept its "
                             "retained positions before moving")
    for a, s in tgt.items():
        ax = table[a]
        if not ax.min_steps <= s <= ax.max_steps:
            return ("range", f"{a} target {ax.to_mm(s):.3f} mm is outside its travel "
                             f"[{ax.min_mm:g}, {ax.max_mm:g}] mm")
    for a, s in tgt.items():
        ax = table[a]
        dist = abs(s - state.positions[a]) / ax.steps_per_mm
        # one micro-step of slack for rounding of targets
        if dist > ax.max_speed_mm_s * dur + 1.0 / ax.steps_per_mm + 1e-9:
            need = dist / ax.max_speed_mm_s
            return ("speed", f"{a} would move {dist:.3f} mm in {dur:.3f} s, faster than its "
                             f"{ax.max_speed_mm_s:g} mm/s limit (needs >= {need:.3f} s)")
    base = table["base"]
    dbase = (tgt.get("base", state.positions["base"]) - state.positions["base"])
    dbase_mm = dbase / base.steps_per_mm
    for k in range(1, N_FJMS + 1):
        if not state.jammed[k]:
            continue
        a = f"fjm{k}"
        ax = table[a]
        dk_mm = (tgt.get(a, state.positions[a]) - state.positions[a]) / ax.steps_per_mm
        if dk_mm == 0 and dbase == 0:
            continue
        # the FJM's tip in the world is base + depth: it must not move while jammed
        tol = 0.5 / ax.steps_per_mm + 0.5 / base.steps_per_mm + 1e-9
        if abs(dk_mm + dbase_mm) > tol:
            return ("jammed", f"FJM {k} is jammed and would move {dk_mm + dbase_mm:+.3f} mm in "
                              f"the world (base {dbase_mm:+.3f} mm, depth {dk_mm:+.3f} mm); "
                              "release it first or retract it with the base")
    if any(a in TENDON_AXES for a in tgt):
        # pulls since the bend reference, shared by the joints freed since (sec. 5)
        pulls = relative_pulls_mm(state, tgt, table)
        n = steered_joints(state, tgt.get("base", state.positions["base"]), table)
        tol = bend_tolerance_mm(table)
        if not bend_allowed(pulls, table, n, tol):
            b = implied_bend_deg(pulls, table, tol, n)
            shown = f"{b:.2f} deg" if math.isfinite(b) else "an impossible bend"
            return ("bend", f"tendon pulls {', '.join(f'{v:+.3f}' for v in pulls.values())} mm "
                            f"since the last jam need a bend of {shown} on the {n} steered "
                            f"head joint(s), beyond the {table.bend_limit_deg:g} deg limit")
    return None


def _tip_mm(state: MachineState, k: int, table: AxisTable) -> float:
    """World tip of FJM k, mm: base + insertion depth."""
    return (state.positions["base"] / table["base"].steps_per_mm
            + state.positions[f"fjm{k}"] / table[f"fjm{k}"].steps_per_mm)


def _next_ref(state: MachineState, cmd: Command, table: AxisTable) -> BendRef:
    """The bend reference after ``cmd`` (docs/protocol.md sec. 5).

    * Home: the root (tendons and base at 0).
    * Jam of a released FJM k that is (one of) the most advanced FJMs (world tip within
      L/2 of the largest) after the base advanced >= one segment since the reference:
      a new reference at the current positions, anchored by k.  Without an advance
      it re-references nothing (so Release-pull-Jam-Release-pull cannot stack bends
      on one joint); if k reaches the reference's tip (within L/2) it anchors it.
    * Release of FJM k: k leaves every anchor set; a reference left without anchors
      is dropped and the older one applies again (the shape it held is free again).
    """
    ref = state.ref
    if isinstance(cmd, Home):
        return BendRef()
    if isinstance(cmd, Release):
        return ref.without(cmd.fjm) if state.jammed[cmd.fjm] else ref
    if not isinstance(cmd, Jam) or state.jammed[cmd.fjm]:
        return ref
    k = cmd.fjm
    spm = table["base"].steps_per_mm
    half = 0.5 * table.segment_length_mm
    tip = _tip_mm(state, k, table)
    adv = (state.positions["base"] - ref.base) / spm
    lead = max(_tip_mm(state, j, table) for j in range(1, N_FJMS + 1))
    if adv + 1.0 / spm >= table.segment_length_mm and tip >= lead - half:
        return BendRef(tuple(state.positions[a] for a in TENDON_AXES),
                       state.positions["base"], tip, frozenset({k}), ref)
    if ref.prev is not None and tip >= ref.tip_mm - half:
        return replace(ref, anchors=ref.anchors | {k})
    return ref


def apply_command(state: MachineState, cmd: Command, table: AxisTable = PROTOTYPE_AXES
                  ) -> MachineState:
    """The state after ``cmd`` completes (no checks; see :func:`check_command`)."""
    s = state.copy()
    s.ref = _next_ref(state, cmd, table)
    if isinstance(cmd, Jam):
        s.jammed[cmd.fjm] = True
    elif isinstance(cmd, Release):
        s.jammed[cmd.fjm] = False
    elif isinstance(cmd, Home):
        s.jammed = dict.fromkeys(range(1, N_FJMS + 1), False)
        s.positions = dict.fromkeys(AXES, 0)
        s.homed = True
    else:
        tt = command_targets(cmd, s, table)
        if tt is not None:
            s.positions.update(tt[0])
    return s


def command_duration_s(cmd: Command, state: MachineState, table: AxisTable = PROTOTYPE_AXES
                       ) -> float:
    """Nominal execution time of ``cmd`` from ``state``, s (for ETAs)."""
    if isinstance(cmd, (Jam, Release)):
        return 0.0 if state.jammed[cmd.fjm] == isinstance(cmd, Jam) else table.vacuum_switch_s
    if isinstance(cmd, Dwell):
        return cmd.seconds
    if isinstance(cmd, Home):
        t = command_targets(cmd, state, table)[1]
        return t + (table.vacuum_switch_s if any(state.jammed.values()) else 0.0)
    return command_targets(cmd, state, table)[1]


def check_schedule(schedule: list[Command], table: AxisTable = PROTOTYPE_AXES,
                   initial: MachineState | None = None) -> list[MachineState]:
    """Run the board's interlocks over a whole schedule from ``initial`` (default:
    homed at 0 mm with every FJM released, i.e. the state after ``Home``).

    Returns the state after each command (len(schedule) states).  Raises
    :class:`InterlockViolation` naming ``schedule[i]`` and the rule at the first
    command the board would refuse.
    """
    state = initial.copy() if initial is not None else MachineState()
    states = []
    for i, cmd in enumerate(schedule):
        cmd.validate(f"schedule[{i}]")
        bad = check_command(state, cmd, table)
        if bad is not None:
            raise InterlockViolation(
                f"schedule[{i}] ({cmd.describe()}) violates the '{bad[0]}' interlock: "
                f"{bad[1]}.  Fix the schedule (the board would refuse it).",
                field=f"schedule[{i}]", reason=bad[0], index=i)
        state = apply_command(state, cmd, table)
        states.append(state)
    return states


def example_ftl_schedule(cycles: int = 3, bend_deg: float = 10.0, direction_deg: float = 0.0,
                         step_mm: float = 15.0, depth_mm: float = 150.0,
                         order: tuple[int, ...] = (1, 2, 3, 4),
                         table: AxisTable = PROTOTYPE_AXES) -> list[Command]:
    """A hand-written FTL schedule (paper Fig. 1 A2) for demos and tests.

    Start (after Home): insert every FJM to ``depth_mm`` and jam it.  Each cycle:
    release FJM ``order[0]``; advance the base by ``step_mm`` while the jammed FJMs
    retract by the same amount (they stay put in the world, the released one rides
    along); steer the head with the tendons (``bend_deg`` towards ``direction_deg``);
    jam the first FJM; relax the pulled tendons to 0 mm (the paid-out ones stay: the
    held head is bent, and pulling them back to 0 would strain it against the jammed
    FJM, which the board's bend interlock refuses); then for the other FJMs: release,
    extend to ``depth_mm``, jam.  A protocol demo: counted from the jam (the board's
    bend reference, docs/protocol.md sec. 5) later cycles re-pull only the slack.
    """
    first, rest = order[0], order[1:]
    out: list[Command] = []
    for k in order:
        out.append(FjmExtend(k, depth_mm, cycle=0))
    out += [Jam(k, cycle=0) for k in order]
    base = 0.0
    v_base = min(table["base"].max_speed_mm_s, table["fjm1"].max_speed_mm_s)
    for c in range(1, cycles + 1):
        out.append(Release(first, cycle=c))
        base += step_mm
        axes = {"base": base, **{f"fjm{k}": depth_mm - step_mm for k in rest}}
        out.append(Move(axes, round(step_mm / v_base * 1.05, 3), cycle=c,
                        note="advance: base forward, jammed FJMs retract (stay put)"))
        pulls = tendon_pulls_for_bend(bend_deg, direction_deg, table)
        t_pull = max(abs(p) for p in pulls.values()) / table["tendon1"].max_speed_mm_s * 1.05
        out.append(Move(dict(pulls), round(t_pull + 0.001, 3), cycle=c, note="steer the head"))
        out.append(Jam(first, cycle=c))
        out.append(Move({a: min(p, 0.0) for a, p in pulls.items()}, round(t_pull + 0.001, 3),
                        cycle=c, note="relax the pulled tendons"))
        for k in rest:
            out += [Release(k, cycle=c), FjmExtend(k, depth_mm, cycle=c), Jam(k, cycle=c)]
    return out
