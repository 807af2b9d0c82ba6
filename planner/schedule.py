"""FTL cycles -> hardware command schedules (paper Fig. 1 A2, Sec. II-C and III).

A plan's cycles become :mod:`hw.commands` in the order of the paper's cycle:

0. once, at the start: ``Home``; every FJM (released) is extended to the head of
   the straight body and jammed ("Step 0: all FJMs are jammed");
1. ``Release`` the cycle's first FJM;
2. one synchronised ``Move``: the base advances by ``k L`` (``k`` = slots this
   cycle) while every jammed FJM retracts by the same ``k L`` (their tips stay
   put in the world and act as rails; the released FJM rides along with the body);
3. one synchronised ``Move`` steering the ``k`` free head joints: every tendon to
   the length eq. (1) gives for the whole deployed chain (so the pulled tendons
   set the head bend, the others are slack by :data:`TENDON_SLACK` but never
   excessively), and the carried FJM to its own channel length (its channel
   shortens or lengthens as the head bends);
4. one ``Move`` taking the slack of the non-steering tendons up again (every tendon
   at its exact eq. (1) length of the steered shape), then ``Jam`` the first FJM:
   the board re-references its bend check at this jam (docs/protocol.md sec. 5),
   so the next cycle's pulls count from exact lengths, not from slack ones;
5. for every other FJM in the cycle's order: ``Release``, ``FjmExtend`` to the
   depth of the head (its own channel length, eq. (1) at its azimuth), ``Jam``.

Axis positions (absolute, mm, :mod:`hw.commands`): ``base`` = ``m L`` with ``m``
slots deployed; a tendon's pull = the shortening of its channel through the
deployed joints, ``-sum_j (l(theta_j, c - gamma_j, alpha) - l(0, 0, alpha))``;
an FJM reaching the head has depth ``N L + sum_j (l(theta_j, c - gamma_j, beta) -
l(0, 0, beta))`` (``N`` body segments; segments are rigid, so only the joint
passages change the channel length, and the outside part of the body is
straight).  With these, a jammed FJM's world tip (``base + depth``) is fixed
exactly when it retracts at the base's speed (the board's own interlock).

Tendon-only mode (``mode="tdcr"``, the paper's TDCR baseline) schedules no FJM
commands: per cycle, advance the base, then steer with the tendons.

:func:`check_interlocks` runs on every schedule: the board's interlocks
(:func:`hw.commands.check_schedule`: travel, speed, no motion of a jammed FJM in
the world, and the bend rule: the tendon pulls since the last re-referencing jam,
shared by the joints freed since, need no bend beyond 15 deg) on the robot's axis
table (:func:`board_table`) -- the same code the board runs -- plus the planner's
payout rule (no tendon paid out further than a 15 deg bend of the freed joints
needs, so the tendons hold the head).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hw import commands as hwc
from hw.errors import InterlockViolation

from . import kinematics as kin
from . import units
from .errors import InterlockError

#: Slack (m) given to the tendons that do not steer a cycle (paid out beyond their
#: geometric length so they never hold the body, but not so much that they tangle).
TENDON_SLACK = 0.2e-3


@dataclass(frozen=True)
class Cycle:
    """One follow-the-leader cycle (paper Fig. 1 A2, steps 1-8).

    segments : int, number of path slots the body advances this cycle (the
        steered head joints; >= 1).
    bend : rad, bend magnitude theta >= 0 shared by the steered joints (one
        tendon command per cycle steers them together).
    direction : rad, bend direction gamma of the steered joints (docs/conventions.md;
        in 2D 0 for a left turn, pi for a right turn).
    fjm_order : tuple of FJM indices 1..4; the first is released and carried
        with the body, the rest are released, extended and jammed in this order.
        An empty tuple means tendon-only operation (no FJMs).
    """

    segments: int
    bend: float = 0.0
    direction: float = 0.0
    fjm_order: tuple[int, ...] = (1, 2, 3, 4)

    @property
    def joints_advanced(self) -> int:
        """Alias of ``segments`` (contracts.md's mechanics signature)."""
        return self.segments

    def to_json(self) -> dict:
        """File form (deg): segments, bend_deg, direction_deg, fjm_order."""
        return {"segments": int(self.segments), "bend_deg": float(units.rad_to_deg(self.bend)),
                "direction_deg": float(units.rad_to_deg(self.direction)) % 360.0,
                "fjm_order": [int(k) for k in self.fjm_order]}

    @classmethod
    def from_json(cls, d: dict) -> Cycle:
        return cls(segments=int(d["segments"]), bend=units.deg_to_rad(float(d["bend_deg"])),
                   direction=units.deg_to_rad(float(d["direction_deg"])),
                   fjm_order=tuple(int(k) for k in d["fjm_order"]))


# --------------------------------------------------------------------------- axis table
def board_table(spec) -> hwc.AxisTable:
    """The board's axis table for robot ``spec``: the prototype's axes (speeds,
    resolutions) with the cap geometry of ``spec`` and travel ranges that cover
    this robot's chain (every joint at the 15 deg limit), never narrower than the
    prototype's.  ``segment_length_mm`` is the robot's L and ``steer_joints`` (the
    cap on the joints one tendon command may steer) its segment count N: the board
    divides the pulls since the last re-referencing jam by the joints the base
    advanced since (docs/protocol.md sec. 5), so its bend check is the strict
    per-cycle head rule."""
    base = hwc.PROTOTYPE_AXES
    N = spec.segment_count
    L_mm = units.m_to_mm(spec.segment_length)
    r = spec.cap_radius
    lim = spec.bend_limit_max
    az = np.linspace(0, 2 * math.pi, 73)

    def span(psi):
        dl = kin.passage_length(lim, az, psi, r) - kin.passage_length(0.0, 0.0, psi, r)
        return units.m_to_mm(float(dl.max())), units.m_to_mm(float(-dl.min()))
    t_out, t_in = span(spec.tendon_polar)
    f_out, _ = span(spec.fjm_polar)
    slack = units.m_to_mm(TENDON_SLACK)
    axes = []
    for a in base.axes:
        if a.kind == "base":
            a = replace(a, max_mm=max(a.max_mm, N * L_mm + 1.0))
        elif a.kind == "tendon":
            a = replace(a, min_mm=min(a.min_mm, -(N * t_out + slack + 1.0)),
                        max_mm=max(a.max_mm, N * t_in + 1.0))
        else:
            a = replace(a, max_mm=max(a.max_mm, N * L_mm + N * f_out + 1.0))
        axes.append(a)
    return replace(base, axes=tuple(axes), vacuum_switch_s=float(spec.jam_switch_time),
                   cap_radius_mm=float(units.m_to_mm(r)),
                   tendon_polar_deg=float(units.rad_to_deg(spec.tendon_polar)),
                   tendon_azimuths_deg=tuple(float(units.rad_to_deg(x)) % 360.0
                                             for x in spec.tendon_azimuths),
                   bend_limit_deg=float(units.rad_to_deg(lim)), steer_joints=max(1, N),
                   segment_length_mm=float(L_mm))


# --------------------------------------------------------------------------- geometry
def channel_deltas(spec, bends, directions, kind: str) -> np.ndarray:
    """Per joint, per channel change of the passage length from straight, m: (n, n_ch).

    ``l(theta_j, c - gamma_j, psi) - l(0, 0, psi)`` (eq. 1 via
    :func:`planner.kinematics.channel_lengths`); > 0 the channel lengthens."""
    psi = spec.tendon_polar if kind == "tendon" else spec.fjm_polar
    l0 = float(kin.passage_length(0.0, 0.0, psi, spec.cap_radius))
    return kin.channel_lengths(spec, np.asarray(bends, float), np.asarray(directions, float),
                               kind) - l0


def _move_time(delta: dict, table: hwc.AxisTable) -> float:
    t = 0.0
    for a, d in delta.items():
        t = max(t, abs(d) / table[a].max_speed_mm_s)
    # round up to the millisecond so rounding never breaks the speed limit
    return math.ceil(t * 1000.0 + 1e-9) / 1000.0


# --------------------------------------------------------------------------- compile
def compile_schedule(problem_or_spec, bends, directions, cycles, *, mode: str = "fjm",
                     table: hwc.AxisTable | None = None) -> list:
    """Compile a plan into a list of :mod:`hw.commands` commands (module docstring).

    Parameters
    ----------
    problem_or_spec : a Problem (its robot) or a RobotSpec.
    bends : (n,) rad joint bend magnitudes of the path slots; directions : (n,) rad.
    cycles : list of :class:`Cycle`; their ``segments`` must sum to n.  Each
        cycle's bend/direction must equal its slots' (one tendon command steers them).
    mode : "fjm" or "tdcr" (no FJM commands).
    table : the board's axis table (default :func:`board_table` of the robot).

    Returns the schedule (commands annotated with ``cycle`` and ``note``).  The
    schedule is checked with :func:`check_interlocks` before it is returned.
    """
    spec = getattr(problem_or_spec, "robot", problem_or_spec)
    table = table or board_table(spec)
    th = np.asarray(bends, float).ravel()
    gm = np.asarray(directions, float).ravel()
    n = th.size
    if sum(c.segments for c in cycles) != n or any(c.segments < 1 for c in cycles):
        raise ValueError(f"cycles advance {sum(c.segments for c in cycles)} slots, the path "
                         f"has {n}")
    if mode not in ("fjm", "tdcr"):
        raise ValueError(f"mode must be 'fjm' or 'tdcr', not {mode!r}")
    j = 0
    for ci, c in enumerate(cycles):
        bv = kin.to_bend_vector(th[j:j + c.segments], gm[j:j + c.segments])
        cv = kin.to_bend_vector(c.bend, c.direction)
        if np.max(np.abs(bv - cv)) > 1e-6:
            raise ValueError(f"cycle {ci}: its slots' bends differ from the cycle's shared "
                             "bend (one tendon command steers them together)")
        j += c.segments
    N = spec.segment_count
    L = units.m_to_mm(spec.segment_length)
    dt = units.m_to_mm(channel_deltas(spec, th, gm, "tendon"))   # (n, 4) mm
    df = units.m_to_mm(channel_deltas(spec, th, gm, "fjm"))      # (n, 4) mm
    slack = units.m_to_mm(TENDON_SLACK)
    nf = spec.fjm_count
    fjm = mode == "fjm"
    sched: list = [hwc.Home(note="home: every FJM vented, every axis at 0 mm")]
    pos = {a: 0.0 for a in hwc.AXES}
    if fjm:
        for k in range(1, nf + 1):
            d = N * L
            sched.append(hwc.FjmExtend(k, d, duration_s=_move_time({f"fjm{k}": d}, table),
                                       note=f"FJM {k} to the head of the straight body"))
            sched.append(hwc.Jam(k, note=f"jam FJM {k} (step 0: all FJMs jammed)"))
            pos[f"fjm{k}"] = d
    m = 0
    for ci, c in enumerate(cycles):
        k = c.segments
        order = tuple(c.fjm_order) if fjm else ()
        if fjm and sorted(order) != list(range(1, nf + 1)):
            raise ValueError(f"cycle {ci}: fjm_order {order} must order FJMs 1..{nf}")
        first = order[0] if order else None
        if first is not None:
            sched.append(hwc.Release(first, cycle=ci, note=f"release FJM {first}"))
        # advance: base + k L, jammed FJMs retract by k L (stay put in the world)
        adv = {"base": pos["base"] + k * L}
        for f in order[1:]:
            adv[f"fjm{f}"] = pos[f"fjm{f}"] - k * L
        delta = {a: v - pos[a] for a, v in adv.items()}
        sched.append(hwc.Move(adv, _move_time(delta, table), cycle=ci,
                              note=f"advance {k} segment(s), jammed FJMs retract with the base"))
        pos.update(adv)
        # steer: tendons to the eq. (1) length of the deployed chain
        new = slice(m, m + k)
        pulls = -dt[: m + k].sum(axis=0)
        head = -dt[new].sum(axis=0)          # shortening over the freed joints
        steer = {}
        for t in range(dt.shape[1]):
            p = float(pulls[t])
            if head[t] <= 1e-9:              # not pulled this cycle: slack, not excessive
                p -= slack
            steer[f"tendon{t + 1}"] = p
        if first is not None:
            steer[f"fjm{first}"] = N * L + float(df[: m + k, first - 1].sum())
        delta = {a: v - pos[a] for a, v in steer.items()}
        bend_deg = units.rad_to_deg(c.bend)
        sched.append(hwc.Move(steer, _move_time(delta, table), cycle=ci,
                              note=f"steer {k} head joint(s) {bend_deg:.2f} deg towards "
                                   f"{units.rad_to_deg(c.direction) % 360:.0f} deg"))
        pos.update(steer)
        if first is not None:
            # take the slack up before the jam (the board's bend reference, sec. 5)
            taut = {f"tendon{t + 1}": float(pulls[t]) for t in range(dt.shape[1])}
            delta = {a: v - pos[a] for a, v in taut.items()}
            sched.append(hwc.Move(taut, _move_time(delta, table), cycle=ci,
                                  note="take up the tendon slack (exact lengths)"))
            pos.update(taut)
            sched.append(hwc.Jam(first, cycle=ci, note=f"jam FJM {first}"))
        for f in order[1:]:
            sched.append(hwc.Release(f, cycle=ci, note=f"release FJM {f}"))
            d = N * L + float(df[: m + k, f - 1].sum())
            sched.append(hwc.FjmExtend(f, d, duration_s=_move_time({f"fjm{f}": d - pos[f"fjm{f}"]},
                                                                   table),
                                       cycle=ci, note=f"extend FJM {f} to the head"))
            pos[f"fjm{f}"] = d
            sched.append(hwc.Jam(f, cycle=ci, note=f"jam FJM {f}"))
        m += k
    check_interlocks(sched, spec, table=table)
    return sched


# --------------------------------------------------------------------------- checks
def check_interlocks(schedule, spec, *, table: hwc.AxisTable | None = None) -> list:
    """Raise :class:`~planner.errors.InterlockError` if ``schedule`` breaks an interlock.

    Checks (from the homed state, every FJM released): the board's rules via
    :func:`hw.commands.check_schedule` on :func:`board_table` (travel limits,
    speed limits, no jammed FJM moving in the world, and the bend rule: the pulls
    since the last re-referencing ``Jam`` must be reachable with the joints freed
    since (base advance / L) bent at most 15 deg -- exactly what the board
    checks), and the planner's payout rule: no tendon paid out, relative to that
    reference, beyond what a 15 deg bend of the freed joints needs plus
    :data:`TENDON_SLACK`.  Returns the machine states.
    """
    table = table or board_table(spec)
    try:
        states = hwc.check_schedule(list(schedule), table)
    except InterlockViolation as exc:
        d = getattr(exc, "diagnostics", {}) or {}
        raise InterlockError(getattr(exc, "message", str(exc)), reason=d.get("reason"),
                             index=d.get("index")) from exc
    except hwc.ScheduleError as exc:  # malformed command
        raise InterlockError(str(exc), reason="malformed") from exc
    limit = units.rad_to_deg(spec.bend_limit_max)
    slack = units.m_to_mm(TENDON_SLACK)
    max_payout_mm = units.m_to_mm(float(
        kin.passage_length(spec.bend_limit_max, math.pi, spec.tendon_polar, spec.cap_radius)
        - kin.passage_length(0.0, 0.0, spec.tendon_polar, spec.cap_radius)))
    q = hwc.bend_tolerance_mm(table)
    prev = hwc.MachineState()
    for i, (cmd, st) in enumerate(zip(schedule, states, strict=True)):
        if any(st.positions[a] != prev.positions[a] for a in hwc.TENDON_AXES) and \
                not isinstance(cmd, hwc.Home):
            # the board's bend reference and steered joints (hw.commands, same code)
            rel = hwc.relative_pulls_mm(prev, st.positions, table)
            k = hwc.steered_joints(prev, st.positions["base"], table)
            pay = max(-rel[a] for a in hwc.TENDON_AXES)
            pay_max = k * max_payout_mm + slack + q
            if pay > pay_max + 1e-9:
                raise InterlockError(
                    f"schedule[{i}] ({cmd.describe()}) pays a tendon out by {pay:.3f} mm, "
                    f"more than a {limit:g} deg bend of the {k} freed joint(s) needs "
                    f"({pay_max:.3f} mm incl. slack), so the head could bend further than "
                    "the limit.  Fix the plan's bends (the optimiser never exceeds the limit).",
                    reason="bend", index=i)
        prev = st
    return states


def implied_head_bend(pulls, spec, joints: int = 1) -> float:
    """Smallest equal bend (rad) of ``joints`` free joints that makes every pulled
    tendon taut; ``inf`` if no bend up to ``2 alpha`` can (eq. 1 inverted exactly).

    ``pulls`` : per tendon (spec.tendon_azimuths order) shortening in m over the
    freed joints (> 0 pulled; <= 0 slack, ignored).  With ``A = 2r sin(alpha)
    sin(theta/2)``, ``B = 2r cos(alpha)(1 - cos(theta/2))`` a joint bent by theta
    towards gamma shortens tendon k by ``A cos(c_k - gamma) - B`` (eq. 1), so for a
    given theta the directions that keep tendon k taut form the arc
    ``|c_k - gamma| <= acos((p_k + B) / A)``; theta is feasible iff the arcs of all
    pulled tendons intersect.  Scan of theta in [0, 2 alpha] (0.01 deg), then
    bisection of the first feasible cell to 1e-12 rad.
    """
    r, a = spec.cap_radius, spec.tendon_polar
    az = np.asarray(spec.tendon_azimuths, float)
    p = np.asarray(pulls, float) / max(int(joints), 1)
    on = p > 1e-12
    if not on.any():
        return 0.0
    az, p = az[on], p[on]

    def feasible(theta):
        """(T,) bool: the arcs of all pulled tendons intersect at bends ``theta`` (T,)."""
        theta = np.atleast_1d(theta)
        A = 2 * r * math.sin(a) * np.sin(0.5 * theta)[:, None]
        B = 2 * r * math.cos(a) * (1 - np.cos(0.5 * theta))[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = (p[None, :] + B) / A
        ok = np.all(ratio <= 1 + 1e-9, axis=1) & (A[:, 0] > 0)  # rounding at theta = 2 alpha
        w = np.arccos(np.clip(np.nan_to_num(ratio, nan=2.0), -1, 1))       # (T, K)
        cands = np.concatenate([np.broadcast_to(az, w.shape), az - w, az + w], axis=1)
        d = np.abs((cands[:, :, None] - az[None, None, :] + math.pi) % (2 * math.pi) - math.pi)
        inter = np.any(np.all(d <= w[:, None, :] + 1e-12, axis=2), axis=1)
        return ok & inter

    # The feasible bends need not be monotone in theta (a tendon 53 deg off the bend
    # direction shortens less as theta nears 2 alpha), so scan, then bisect the first
    # feasible cell.
    grid = np.linspace(0.0, 2 * a, 1501)
    f = feasible(grid)
    if not f.any():
        return math.inf
    i = int(np.argmax(f))
    if i == 0:
        return 0.0
    lo, hi = grid[i - 1], grid[i]
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        if feasible(mid)[0]:
            hi = mid
        else:
            lo = mid
    return float(hi)


def schedule_duration(schedule, spec=None, *, table: hwc.AxisTable | None = None) -> float:
    """Nominal execution time of a schedule, s (moves at their durations, jam/release at
    the vacuum switching time, :func:`hw.commands.command_duration_s`)."""
    table = table or (board_table(spec) if spec is not None else hwc.PROTOTYPE_AXES)
    st = hwc.MachineState()
    total = 0.0
    for cmd in schedule:
        total += hwc.command_duration_s(cmd, st, table)
        st = hwc.apply_command(st, cmd, table)
    return total


def estimate_duration(spec, partition, *, mode: str = "fjm",
                      table: hwc.AxisTable | None = None) -> float:
    """Execution time of a cycle partition (tuple of slots per cycle), s, for the
    optimiser's time term: the schedule's duration with straight joints (the bends
    change the motion times by well under 1 %), without the common start-up."""
    table = table or board_table(spec)
    L = units.m_to_mm(spec.segment_length)
    sw = table.vacuum_switch_s
    vb = table["base"].max_speed_mm_s
    vf = table["fjm1"].max_speed_mm_s
    nf = spec.fjm_count
    total = 0.0
    for k in partition:
        adv = k * L / min(vb, vf)
        if mode == "fjm":
            total += adv + 2 * sw + (nf - 1) * (2 * sw + k * L / vf)
        else:
            total += adv
    return total
