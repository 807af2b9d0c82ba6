"""Host crash (kill -9), Ctrl-C and board reset, then --resume, over a real pty with the
host in a subprocess: nothing repeated, nothing skipped."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from hw.commands import AxisTable, example_ftl_schedule, schedule_to_json
from hw.emulator import Emulator
from hw.journal import read_records, replay
from planner.cli import main

SCHED = example_ftl_schedule(4)
TABLE = AxisTable(vacuum_switch_s=0.5)     # at time scale 0.02: 10 ms per switch
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture()
def plan(tmp_path):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"format": "jsnake-plan/1", "schedule": schedule_to_json(SCHED)}))
    return str(p)


def _cli(*args):
    return [sys.executable, "-m", "planner.cli", *args]


def _done_count(journal):
    if not os.path.exists(journal):
        return 0
    with open(journal) as f:
        return sum(1 for line in f if '"type":"done"' in line and '"index":null' not in line)


def _start_and_wait(plan, emu, journal, n_done):
    proc = subprocess.Popen(_cli("execute", plan, "--port", emu.path, "--journal", journal,
                                 "--quiet"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 20
    while _done_count(journal) < n_done:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < t_end
        time.sleep(0.005)
    return proc


def _resume(plan, emu, journal, *extra):
    """`jsnake execute --resume` in this process (the crashed host was the subprocess)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["execute", plan, "--port", emu.path, "--journal", journal, "--resume",
                   "--quiet", *extra])
    return subprocess.CompletedProcess([], rc, out.getvalue(), err.getvalue())


def test_host_killed_mid_schedule_then_resume(plan, tmp_path):
    journal = str(tmp_path / "run.jsonl")
    with Emulator(time_scale=0.02, table=TABLE) as emu:
        proc = _start_and_wait(plan, emu, journal, 25)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(0.6)                      # the board's watchdog trips
        assert len(emu.watchdog_trips) == 1
        snap = emu.snapshot()
        assert all(snap["target_jammed"].values()) and snap["executing"] is None
        done_before = len(replay(journal).done)
        assert 25 <= done_before < len(SCHED)
        r = _resume(plan, emu, journal)
        assert r.returncode == 0, r.stderr
        m = re.search(r"executed (\d+) of (\d+) steps \((\d+) already done\)", r.stdout)
        executed, total, already = map(int, m.groups())
        assert total == len(SCHED) and executed + already == total
        assert already >= done_before      # + any the board finished before the journal
        assert emu.audit(SCHED) == []
    rs = replay(journal)
    assert rs.completed and rs.done == set(range(len(SCHED)))
    recs = read_records(journal)
    assert any(r["type"] == "resync" for r in recs)


def test_ctrl_c_leaves_safe_state_then_resume(plan, tmp_path):
    journal = str(tmp_path / "run.jsonl")
    with Emulator(time_scale=0.02, table=TABLE) as emu:
        proc = _start_and_wait(plan, emu, journal, 20)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 1
        assert "safe state" in err and "--resume" in err
        snap = emu.snapshot()
        assert snap["executing"] is None and not snap["moving"]
        assert all(snap["target_jammed"].values())
        assert snap["fault"] == 2                        # e-stop latched
        r = _resume(plan, emu, journal)
        assert r.returncode == 0, r.stderr
        assert emu.audit(SCHED) == []


def test_board_reset_between_runs_needs_accept_reset(plan, tmp_path):
    journal = str(tmp_path / "run.jsonl")
    with Emulator(time_scale=0.02, table=TABLE) as emu:
        proc = _start_and_wait(plan, emu, journal, 30)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        emu.faults.inject("reset", when="now")
        time.sleep(0.05)
        assert len(emu.resets) == 1
        r = _resume(plan, emu, journal)
        assert r.returncode == 1
        assert "--accept-reset" in r.stderr and "Traceback" not in r.stderr
        r = _resume(plan, emu, journal, "--accept-reset")
        assert r.returncode == 0, r.stderr
        assert emu.audit(SCHED) == []


def test_regression_torn_last_line_then_resume_append_made_the_journal_unreadable(tmp_path):
    """Bug: a host killed inside a write leaves a torn last line (no newline); the resumed
    host appended its records to that same line, so the journal's line 3 was no longer
    JSON and the next --resume failed ("line 3 is not JSON").  Now open_existing closes
    the torn line and marks it with a 'torn' record, and read_records skips exactly it."""
    from hw.journal import Journal

    path = str(tmp_path / "j.jsonl")
    j = Journal.create(path, run_id=5, schedule_sha="ab", n=3, port="/dev/x")
    j.append("intent", index=0, id=1)
    j.close()
    with open(path, "ab") as f:
        f.write(b'{"type":"done","ind')              # torn write
    j = Journal.open_existing(path)
    j.append("done", index=0, id=1)
    j.close()
    recs = read_records(path)
    assert [r["type"] for r in recs] == ["header", "intent", "torn", "done"]
    assert replay(path).done == {0}
    # a non-JSON line elsewhere (not torn, not marked) is still an error
    with open(path, "ab") as f:
        f.write(b"garbage\n")
    j = Journal.open_existing(path)                   # ends with a newline: nothing torn
    j.append("done", index=1, id=2)
    j.close()
    with pytest.raises(Exception, match="line 6 is not JSON"):
        read_records(path)
