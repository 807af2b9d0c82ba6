"""More hostile-user tests of the CLI's error handling (execute, emulate, simulate,
calibrate, the hw journal and schedule loader, the benchmark log writer).

The bar (project brief): bad input gets one paragraph naming the file/field/flag/port
and what to do, exit code 2, no traceback, and nothing lost or half-written.  Each test
runs the real CLI (``planner.cli.main``) on real files in ``tmp_path``; none of them
moves an emulated axis or runs a fit (every error is raised before the work starts).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from cli_helpers import one_error_line, stderr_without_traceback

from planner.cli import main

ROOT = Path(__file__).resolve().parents[1]
C_GENTLE = ROOT / "problems" / "c_gentle.toml"
SAMPLE = ROOT / "tests" / "data" / "hw_sample_plan.json"
GARBAGE = bytes([0x7F, 0x45, 0x4C, 0x82, 0xFF, 0x00, 0x13]) * 40


@pytest.fixture(scope="module")
def plan_data() -> dict:
    """A valid plan dict (the problem's designed bends, compiled and predicted), with
    ``problem.file`` made absolute so that copies in tmp_path still find it."""
    from planner.commands.run import reference_plan
    from planner.problem import load_problem
    plan = reference_plan(load_problem(C_GENTLE))
    plan["problem"]["file"] = str(C_GENTLE)
    return plan


def _write(tmp_path: Path, name: str, data) -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data))          # NaN is written as the bare NaN token
    return p


def _v99(plan: dict) -> dict:
    return {**plan, "format": "jsnake-plan/99"}


def _nan(plan: dict) -> dict:
    return {**plan, "duration_s": math.nan}    # a field planfile.validate_plan skips




# --------------------------------------------------------------------------- execute
def test_execute_v99_plan_is_refused(plan_data, tmp_path, capsys):
    # regression: `jsnake execute v99.json --time-scale 0` executed 177 steps, exit 0
    p = _write(tmp_path, "v99.json", _v99(plan_data))
    assert main(["execute", str(p), "--time-scale", "0", "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert str(p) in msg and "field 'format'" in msg and "jsnake-plan/99" in msg


def test_execute_nan_plan_names_the_field(plan_data, tmp_path, capsys):
    # regression: a plan with "duration_s": NaN executed with exit 0
    p = _write(tmp_path, "nan.json", _nan(plan_data))
    assert main(["execute", str(p), "--time-scale", "0", "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert str(p) in msg and "field 'duration_s' is NaN or infinite" in msg


def test_execute_nan_in_a_bare_schedule_document(tmp_path, capsys):
    p = _write(tmp_path, "s.json", {"schedule": [{"op": "home"},
                                                 {"op": "dwell", "seconds": math.inf}]})
    assert main(["execute", str(p), "--time-scale", "0", "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert str(p) in msg and "schedule[1].seconds" in msg


def test_execute_binary_plan_is_not_a_traceback(tmp_path, capsys):
    p = tmp_path / "garbage.json"
    p.write_bytes(GARBAGE)
    assert main(["execute", str(p), "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert str(p) in msg and "not a text (UTF-8) file" in msg


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_execute_time_scale_must_be_finite_and_nonnegative(value, capsys):
    # regression: execute --time-scale nan -> emulator-thread traceback
    assert main(["execute", str(SAMPLE), "--quiet", "--time-scale", value]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert "--time-scale" in msg and "finite number >= 0" in msg


@pytest.mark.parametrize("value", ["nan", "-1"])
def test_emulate_time_scale_must_be_finite_and_nonnegative(value, tmp_path):
    # regression: `jsnake emulate --time-scale nan` hung (a subprocess with a timeout,
    # so that a regression fails instead of hanging the suite)
    port = tmp_path / "board"
    proc = subprocess.run([sys.executable, "-m", "planner.cli", "emulate", "--port",
                           str(port), "--time-scale", value], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    msg = one_error_line(proc.stderr, "emulate")
    assert "--time-scale" in msg and "finite number >= 0" in msg
    assert not os.path.lexists(port)


def test_execute_journal_that_is_a_folder(tmp_path, capsys):
    # regression: `--journal /tmp/d` said "already exists: pass --resume"
    d = tmp_path / "d"
    d.mkdir()
    assert main(["execute", str(SAMPLE), "--journal", str(d), "--time-scale", "0",
                 "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert f"--journal {d}: is a folder" in msg and "already exists" not in msg
    assert list(d.iterdir()) == []


def test_journal_create_and_open_refuse_a_folder(tmp_path):
    from hw.errors import JournalError
    from hw.journal import Journal
    with pytest.raises(JournalError, match="is a folder"):
        Journal.create(str(tmp_path), run_id=1, schedule_sha="0" * 64, n=1, port="x")
    with pytest.raises(JournalError, match="is a folder"):
        Journal.open_existing(str(tmp_path))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("line, kind", [("[1, 2]", "array"), ('"done"', "string"),
                                        ("7", "number"), ("null", "null")])
def test_journal_record_that_is_not_an_object(line, kind, tmp_path):
    # regression: read_records crashed with AttributeError ('list' has no 'get')
    from hw.errors import JournalError
    from hw.journal import Journal, read_records
    path = str(tmp_path / "j.jsonl")
    with Journal.create(path, run_id=1, schedule_sha="0" * 64, n=1, port="x") as j:
        j.append("boot", boot_id=3)
    with open(path, "a") as f:
        f.write(line + "\n" + json.dumps({"type": "end", "status": "completed"}) + "\n")
    with pytest.raises(JournalError) as ei:
        read_records(path)
    assert (f"journal {path} line 3: record 3 is not a JSON object (it is a JSON {kind})"
            in ei.value.message)
    assert ei.value.exit_code == 2


def test_journal_first_line_not_an_object(tmp_path):
    from hw.errors import JournalError
    from hw.journal import read_records
    p = tmp_path / "j.jsonl"
    p.write_text('["header"]\n{"type": "end"}\n')
    with pytest.raises(JournalError, match=r"line 1: record 1 is not a JSON object \(it is a "
                                           r"JSON array\)"):
        read_records(str(p))


def test_schedule_that_is_an_object_says_it_must_be_a_list(tmp_path, capsys):
    # regression: the message spoke of a missing 'schedule' key / Python type names
    p = _write(tmp_path, "s.json", {"schedule": {"op": "home"}})
    assert main(["execute", str(p), "--quiet"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "execute")
    assert str(p) in msg and "field 'schedule' is an object, expected a list" in msg
    assert "no 'schedule' key" not in msg and "dict" not in msg


# --------------------------------------------------------------------------- simulate
def test_simulate_binary_json_is_not_a_text_file(tmp_path, capsys):
    p = tmp_path / "garbage.json"
    p.write_bytes(GARBAGE)
    assert main(["simulate", str(p)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "simulate")
    assert str(p) in msg and "not a text (UTF-8) file" in msg and "byte 3 is 0x82" in msg


def test_simulate_binary_toml_is_not_a_text_file(tmp_path, capsys):
    p = tmp_path / "garbage.toml"
    p.write_bytes(GARBAGE)
    assert main(["simulate", str(p)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "simulate")
    assert str(p) in msg and "not a text (UTF-8) file" in msg


def test_simulate_params_folder(tmp_path, capsys):
    assert main(["simulate", str(C_GENTLE), "--params", str(tmp_path)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "simulate")
    assert f"'{tmp_path}' is a folder, not a file" in msg and "--params" in msg


def test_simulate_folder_as_file(tmp_path, capsys):
    d = tmp_path / "plans.json"
    d.mkdir()
    assert main(["simulate", str(d)]) == 2
    assert f"'{d}' is a folder" in one_error_line(stderr_without_traceback(capsys), "simulate")


@pytest.mark.parametrize("make, field", [(_v99, "field 'format'"),
                                         (_nan, "field 'duration_s' is NaN or infinite")])
def test_simulate_bad_plan_via_the_shared_loader(make, field, plan_data, tmp_path, capsys):
    # regression: simulate read v99 and NaN plans with exit 0
    p = _write(tmp_path, "p.json", make(plan_data))
    assert main(["simulate", str(p)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "simulate")
    assert str(p) in msg and field in msg


# --------------------------------------------------------------------------- calibrate
def test_calibrate_report_only_output_folder(tmp_path, capsys):
    report = tmp_path / "r.md"
    assert main(["calibrate", "--report-only", "-o", str(tmp_path),
                 "--report", str(report)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "calibrate")
    assert f"'{tmp_path}' is a folder" in msg and "-o" in msg
    assert not report.exists()


def test_calibrate_fit_output_folder_refused_before_fitting(tmp_path, capsys):
    report = tmp_path / "r.md"
    assert main(["calibrate", "-o", str(tmp_path), "--report", str(report)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "calibrate")
    assert f"-o {tmp_path}: is a folder" in msg
    assert "[calibrate] fitting" not in capsys.readouterr().err
    assert not report.exists()


@pytest.mark.parametrize("n", ["-1", "0"])
def test_calibrate_max_evals_must_be_positive(n, tmp_path, capsys):
    out, report = tmp_path / "p.json", tmp_path / "r.md"
    assert main(["calibrate", "--max-evals", n, "-o", str(out), "--report", str(report)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "calibrate")
    assert f"--max-evals is {n}, expected an integer >= 1" in msg
    assert not out.exists() and not report.exists()


def test_calibrate_atomic_write_mode_and_no_temp_left(tmp_path):
    # regression: mkstemp's mode 0600 stayed on the output, and a failed rename left
    # the '.NAME.*.tmp' file behind
    from planner.commands.calibrate import _atomic_write
    from planner.fileio import file_mode
    out = tmp_path / "params.json"
    _atomic_write(out, "{}\n")
    assert out.read_text() == "{}\n"
    assert (out.stat().st_mode & 0o777) == file_mode()
    target = tmp_path / "taken"
    (target / "inner").mkdir(parents=True)          # a non-empty folder: rename fails
    with pytest.raises(OSError):
        _atomic_write(target, "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.json", "taken"]


# --------------------------------------------------------------------------- benchmarks
def test_search_benchmark_log_writer_is_atomic(tmp_path):
    # regression: a fixed 'NAME.tmp' was written next to the target and left behind
    # when the rename failed
    from planner.benchmarks.search import _write_arena_log
    run = SimpleNamespace(ok=False, length=0.0, min_clearance=0.0, time_s=0.25,
                          diagnostics={"propagations": 12})
    log = tmp_path / "arena.log"
    _write_arena_log(log, {("c_gentle", "RRT"): [run]}, 1.0, 1, 0.25)
    text = log.read_text()
    assert "Experiment c_gentle" in text and "0.250000; 0; 0; 12; ; ; " in text
    taken = tmp_path / "taken.log"
    (taken / "inner").mkdir(parents=True)
    with pytest.raises(OSError):
        _write_arena_log(taken, {("c_gentle", "RRT"): [run]}, 1.0, 1, 0.25)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arena.log", "taken.log"]
