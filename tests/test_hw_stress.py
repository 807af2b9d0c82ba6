"""Seeded random schedules over a real pty with random faults (hw/driver + hw/emulator)."""

from __future__ import annotations

import random

import pytest

from hw.commands import (
    PROTOTYPE_AXES,
    Dwell,
    FjmExtend,
    Jam,
    MachineState,
    Move,
    Release,
    TendonPull,
    apply_command,
    check_command,
    check_schedule,
    tendon_pulls_for_bend,
)
from hw.driver import Driver
from hw.emulator import Emulator, FaultInjector

T = PROTOTYPE_AXES


def _dur(state, targets):
    t = 0.0
    for a, v in targets.items():
        ax = T[a]
        t = max(t, abs(ax.to_steps(v) - state.positions[a]) / ax.steps_per_mm
                / ax.max_speed_mm_s)
    return round(t * 1.02 + 0.001, 4)


def random_schedule(n: int, seed: int) -> list:
    """``n`` random commands that respect every board interlock (checked as we go)."""
    rng = random.Random(seed)
    state = MachineState()
    out = []
    while len(out) < n:
        r = rng.random()
        k = rng.randint(1, 4)
        if r < 0.2:
            cmd = Jam(k) if not state.jammed[k] else Release(k)
        elif r < 0.45:
            # base move with every jammed FJM compensating (stays put in the world)
            base_mm = T["base"].to_mm(state.positions["base"])
            new = min(300.0, max(0.0, base_mm + rng.uniform(-5, 10)))
            d = new - base_mm
            axes = {"base": round(new, 3)}
            ok = True
            for j in range(1, 5):
                if state.jammed[j]:
                    dep = T[f"fjm{j}"].to_mm(state.positions[f"fjm{j}"]) - d
                    if not 0 <= dep <= 200:
                        ok = False
                    axes[f"fjm{j}"] = round(dep, 3)
            if not ok:
                continue
            cmd = Move(axes, _dur(state, axes))
        elif r < 0.65:
            free = [j for j in range(1, 5) if not state.jammed[j]]
            if not free:
                continue
            j = rng.choice(free)
            cmd = FjmExtend(j, round(rng.uniform(0, 200), 3))
        elif r < 0.85:
            pulls = tendon_pulls_for_bend(rng.uniform(0, 15), rng.uniform(0, 360))
            axes = {a: round(v, 4) for a, v in pulls.items()}
            cmd = Move(axes, _dur(state, axes))
        elif r < 0.95:
            cmd = TendonPull(rng.randint(1, 4), round(rng.uniform(-2.0, 0.0), 3))
        else:
            cmd = Dwell(round(rng.uniform(0, 0.01), 4))
        if check_command(state, cmd, T) is not None:
            continue
        state = apply_command(state, cmd, T)
        out.append(cmd)
    return out


def _run(n, seed, rates, accept_reset=True):
    sched = random_schedule(n, seed)
    final = check_schedule(sched)[-1]
    faults = FaultInjector(rates=rates, seed=seed, delay_s=0.03, disconnect_s=0.1)
    with Emulator(time_scale=0.0, faults=faults, seed=seed) as emu:
        d = Driver(emu.path)
        d.open()
        res = d.execute(sched, accept_reset=accept_reset)
        snap = emu.snapshot()
        done = [e for e in emu.log if e["event"] == "done" and e["tag"] != 0xFFFFFFFF]
        d.close()
    return sched, final, res, snap, done, faults


@pytest.mark.parametrize("seed", [1])
def test_random_10k_commands_with_1pct_faults(seed):
    rates = {k: 0.01 / 9 for k in ("drop", "corrupt", "duplicate", "reorder", "delay", "noise",
                                   "busy", "reset", "disconnect")}
    sched, final, res, snap, done, faults = _run(10_000, seed, rates)
    assert res.status == "completed"
    # every schedule step completed exactly once, in order
    assert [e["tag"] for e in done] == list(range(len(sched)))
    assert snap["positions"] == final.positions
    assert snap["jammed"] == final.jammed
    assert sum(faults.counts.values()) > 50, faults.counts
