"""`jsnake execute` / `jsnake emulate` error paths and happy paths (real ptys)."""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import sys
import time

import pytest

from hw.commands import FjmExtend, Jam, example_ftl_schedule, schedule_to_json
from hw.driver import Driver
from hw.emulator import Emulator
from planner.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(ROOT, "tests", "data", "hw_sample_plan.json")


def test_sample_plan_is_the_example_schedule():
    with open(SAMPLE) as f:
        assert json.load(f)["schedule"] == schedule_to_json(example_ftl_schedule(3))


def test_dead_port_exit_2(capsys, tmp_path):
    port = str(tmp_path / "no-such-port")
    assert main(["execute", SAMPLE, "--port", port]) == 2
    err = capsys.readouterr().err
    assert port in err and "jsnake emulate" in err and "Traceback" not in err


def test_not_a_serial_port_exit_2(capsys, tmp_path):
    f = tmp_path / "plain-file"
    f.write_text("")
    assert main(["execute", SAMPLE, "--port", str(f)]) == 2
    assert f"cannot open serial port {f}" in capsys.readouterr().err


def test_silent_port_exit_2(capsys):
    master, slave = pty.openpty()          # a real tty with nothing behind it
    try:
        port = os.ttyname(slave)
        assert main(["execute", SAMPLE, "--port", port]) == 2
        err = capsys.readouterr().err
        assert f"no JammingSnake board answered on {port}" in err
    finally:
        os.close(master)
        os.close(slave)


def test_bad_plan_names_file_and_field(capsys, tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"schedule": [{"op": "home"}, {"op": "jam", "fjm": 7}]}))
    assert main(["execute", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "schedule[1].fjm" in err


def test_interlock_violation_refused_before_anything_moves(capsys, tmp_path):
    p = tmp_path / "unsafe.json"
    p.write_text(json.dumps({"schedule": schedule_to_json(
        [FjmExtend(1, 10.0), Jam(1), FjmExtend(1, 20.0)])}))
    with Emulator(time_scale=0.0) as emu:
        assert main(["execute", str(p), "--port", emu.path]) == 2
        assert emu.log == []
    err = capsys.readouterr().err
    assert "schedule[2]" in err and "jammed" in err


def test_execute_with_builtin_emulator(capsys):
    assert main(["execute", SAMPLE, "--time-scale", "0"]) == 0
    out = capsys.readouterr()
    assert "executed 50 of 50 steps" in out.out
    assert "base 45.000" in out.out
    assert "[   50/50]" in out.err              # progress display on stderr


def test_emulate_prints_port_and_takes_control_fifo(tmp_path):
    port = str(tmp_path / "board")
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "emulate", "--port", port,
                             "--time-scale", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().strip()
        assert line == port
        assert os.path.islink(port) and os.readlink(port).startswith("/dev/pts/")
        d = Driver(port)
        boot = d.open().boot_id
        with open(port + ".ctl", "w") as ctl:
            ctl.write("reset\n")
        t_end = time.monotonic() + 3
        while d.identify().boot_id == boot:
            assert time.monotonic() < t_end
            time.sleep(0.02)
        d.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
    assert proc.returncode == 0
    assert not os.path.lexists(port)


def _robot_plan(tmp_path, sched):
    from planner.robot import RobotSpec
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"robot": RobotSpec().to_mm_dict(),
                             "schedule": schedule_to_json(sched)}))
    return str(p)


def test_builtin_emulator_takes_the_plans_robot_table(capsys, tmp_path):
    from hw.commands import PROTOTYPE_AXES, Home, Move, check_schedule
    from hw.errors import InterlockViolation
    from planner.commands.execute import board_table_for_plan

    # 4 free joints after a 60 mm advance, steered by a 2.5 mm pull (0.625 mm per joint,
    # about 11 deg each): beyond the prototype's head-only tendon travel (2 mm)
    sched = [Home(), Move({"base": 60.0}, 6.0), Move({"tendon1": 2.5, "tendon3": -9.0}, 3.0)]
    p = _robot_plan(tmp_path, sched)
    table = board_table_for_plan(p)
    assert table.steer_joints == 12 and table["tendon1"].max_mm > 2.5
    check_schedule(sched, table)
    with pytest.raises(InterlockViolation) as ei:
        check_schedule(sched, PROTOTYPE_AXES)
    assert ei.value.diagnostics["reason"] == "range"
    assert main(["execute", p, "--time-scale", "0", "--quiet"]) == 0
    assert "executed 3 of 3 steps" in capsys.readouterr().out


def test_plan_with_impossible_head_bend_refused_before_anything_moves(capsys, tmp_path):
    from hw.commands import Home, Move
    # 2.5 mm on tendon 1 with no joint freed (no base advance): beyond any 15 deg bend
    p = _robot_plan(tmp_path, [Home(), Move({"tendon1": 2.5, "tendon3": -9.0}, 3.0)])
    from planner.commands.execute import board_table_for_plan
    with Emulator(time_scale=0.0, table=board_table_for_plan(p)) as emu:
        assert main(["execute", p, "--port", emu.path, "--quiet"]) == 2
        assert emu.log == []
    err = capsys.readouterr().err
    assert "schedule[1]" in err and "15 deg limit" in err
