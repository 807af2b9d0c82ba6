"""Hostile-user tests of the CLI's error handling: bad files, bad paths, bad numbers.

The bar (project brief): bad input gets one paragraph naming the file/field/flag and
what to do, exit code 2, no traceback, and nothing lost or half-written.  Each test runs
the real CLI (``planner.cli.main``) on real files in ``tmp_path``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import one_error_line, stderr_without_traceback

from planner.cli import main

ROOT = Path(__file__).resolve().parents[1]
C_GENTLE = ROOT / "problems" / "c_gentle.toml"
INFEASIBLE = ROOT / "problems" / "bad" / "infeasible_narrow.toml"
GARBAGE = bytes([0x7F, 0x45, 0x4C, 0x82, 0xFF, 0x00, 0x13]) * 40


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory) -> Path:
    """A valid plan (the problem's designed bends, compiled and predicted) on disk."""
    from planner.commands.run import reference_plan
    from planner.planfile import write_plan
    from planner.problem import load_problem
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    write_plan(path, reference_plan(load_problem(C_GENTLE)))
    return path




# --------------------------------------------------------------------------- plan inputs
def test_preview_plan_path_is_a_directory(tmp_path, capsys):
    # regression: said "plan file '/tmp/c/d' does not exist" for a folder
    out = tmp_path / "p.png"
    assert main(["preview", str(tmp_path), "-o", str(out), "--no-compare"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert f"'{tmp_path}' is a folder" in msg and "jsnake plan" in msg
    assert not out.exists()


def test_preview_binary_plan_is_bad_input_not_a_traceback(tmp_path, capsys):
    # regression: UnicodeDecodeError traceback, exit 1
    bad = tmp_path / "garbage.json"
    bad.write_bytes(GARBAGE)
    assert main(["preview", str(bad), "-o", str(tmp_path / "p.png")]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert str(bad) in msg and "not a text (UTF-8) file" in msg and "byte 3 is 0x82" in msg


def test_problem_file_given_where_a_plan_is_expected(tmp_path, capsys):
    assert main(["preview", str(C_GENTLE), "-o", str(tmp_path / "p.png")]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert "is a problem file, not a plan" in msg and f"jsnake plan {C_GENTLE}" in msg


def test_plan_with_nan_names_the_field(plan_file, tmp_path, capsys):
    # regression: json.loads accepts NaN, and the preview drew the plan with exit 0
    data = json.loads(plan_file.read_text())
    data["duration_s"] = math.nan               # a field planfile.validate_plan skips
    bad = tmp_path / "nan.json"
    bad.write_text(json.dumps(data))            # writes the bare NaN token
    out = tmp_path / "p.png"
    assert main(["preview", str(bad), "-o", str(out), "--no-compare"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert "field 'duration_s' is NaN or infinite" in msg
    assert not out.exists()


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(format="jsnake-plan/99"), "'format'"),
    (lambda d: d.pop("path"), "'path'"),
    (lambda d: d["path"]["joints"][0].update(bend_deg="ten"), "'path.joints[0].bend_deg'"),
])
def test_malformed_plan_names_the_field(plan_file, tmp_path, capsys, edit, field):
    data = json.loads(plan_file.read_text())
    edit(data)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    assert main(["preview", str(bad), "-o", str(tmp_path / "p.png"), "--no-compare"]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert str(bad) in msg and field in msg


# --------------------------------------------------------------------------- output paths
def test_preview_output_under_a_file_is_refused_before_any_work(plan_file, tmp_path, capsys):
    # regression: NotADirectoryError traceback after the whole simulation
    blocker = tmp_path / "blocker"
    blocker.write_text("keep me")
    assert main(["preview", str(plan_file), "-o", str(blocker / "x.png")]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "preview")
    assert f"'{blocker}' is a file, not a folder" in msg and "-o" in msg
    assert blocker.read_text() == "keep me"


def test_preview_output_that_is_a_directory(plan_file, tmp_path, capsys):
    # regression: IsADirectoryError traceback from os.replace
    d = tmp_path / "out.png"
    d.mkdir()
    assert main(["preview", str(plan_file), "-o", str(d)]) == 2
    assert "is a folder" in one_error_line(stderr_without_traceback(capsys), "preview")
    assert d.is_dir() and not any(d.iterdir())


def test_existing_output_survives_a_failed_preview(plan_file, tmp_path, capsys):
    out = tmp_path / "p.png"
    out.write_bytes(b"previous image")
    for argv in (["--dpi", "0"], ["--animate", str(tmp_path / "a.mp4")], ["--frames", "0"]):
        assert main(["preview", str(plan_file), "-o", str(out), *argv]) == 2
        assert argv[0] in one_error_line(stderr_without_traceback(capsys), "preview")
    assert out.read_bytes() == b"previous image"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]   # no temp files


def test_report_bad_journal_and_bad_output(tmp_path, capsys):
    assert main(["report", str(tmp_path), "-o", str(tmp_path / "r.png")]) == 2
    assert "journal" in one_error_line(stderr_without_traceback(capsys), "report")
    bad = tmp_path / "j.jsonl"
    bad.write_bytes(GARBAGE)
    assert main(["report", str(bad), "-o", str(tmp_path / "r.png")]) == 2
    assert "not a text (UTF-8) file" in one_error_line(stderr_without_traceback(capsys), "report")
    assert not (tmp_path / "r.png").exists()


# --------------------------------------------------------------------------- run / bench
def test_run_rejects_bad_paths_and_numbers_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file.txt"
    blocker.write_text("keep me")
    cases = [
        (["run", str(C_GENTLE), "-o", str(blocker), "--reference"], "is a file, not a folder"),
        (["run", str(tmp_path), "-o", str(tmp_path / "o")], "is a folder, not a file"),
        # regression: --target-s nan ran the emulator in real time (minutes)
        (["run", str(C_GENTLE), "-o", str(tmp_path / "o"), "--target-s", "nan"], "--target-s"),
        # regression: --target-s -3 failed late with HwInputError about --time-scale
        (["run", str(C_GENTLE), "-o", str(tmp_path / "o"), "--target-s", "-3"], "--target-s"),
    ]
    for argv, want in cases:
        assert main(argv) == 2, argv
        assert want in one_error_line(stderr_without_traceback(capsys), "run")
    assert blocker.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


def test_run_failed_problem_leaves_no_empty_or_partial_folder(tmp_path, capsys):
    # regression: an infeasible problem left an empty OUTDIR/infeasible_narrow/
    assert main(["run", str(INFEASIBLE), "-o", str(tmp_path)]) == 2
    capsys.readouterr()
    assert list(tmp_path.iterdir()) == []


def test_run_swap_keeps_previous_outputs_until_the_new_ones_are_complete(tmp_path):
    from planner.commands.run import _park_partial, _swap_in
    final = tmp_path / "c_gentle"
    final.mkdir()
    (final / "plan.json").write_text("old")
    stage = tmp_path / ".c_gentle.partial"
    stage.mkdir()
    (stage / "plan.json").write_text("half")
    kept = _park_partial(stage, tmp_path / "c_gentle.failed")   # a failed attempt
    assert kept == tmp_path / "c_gentle.failed" and (kept / "plan.json").read_text() == "half"
    assert (final / "plan.json").read_text() == "old"
    stage.mkdir()
    (stage / "plan.json").write_text("new")
    (stage / "report.png").write_text("new")
    _swap_in(stage, final)                                      # a complete attempt
    assert sorted(p.name for p in final.iterdir()) == ["plan.json", "report.png"]
    assert (final / "plan.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c_gentle", "c_gentle.failed"]
    empty = tmp_path / ".x.partial"
    empty.mkdir()
    assert _park_partial(empty, tmp_path / "x.failed") is None and not empty.exists()


def test_bench_out_dir_that_is_a_file(tmp_path, capsys):
    # regression: FileExistsError traceback from mkdir
    blocker = tmp_path / "bench"
    blocker.write_text("keep me")
    assert main(["bench", "mechanics", "--out-dir", str(blocker), "--quick"]) == 2
    assert "--out-dir" in one_error_line(stderr_without_traceback(capsys), "bench")
    assert blocker.read_text() == "keep me"


# --------------------------------------------------------------------------- cli safety nets
def test_check_directory_and_binary(tmp_path, capsys):
    bad = tmp_path / "g.toml"
    bad.write_bytes(GARBAGE)
    assert main(["check", str(tmp_path), str(bad)]) == 2
    err = stderr_without_traceback(capsys)
    assert "is a directory" in err and "not a text (UTF-8) file" in err


def test_unknown_flag_names_the_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["check", str(C_GENTLE), "--bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: jsnake check" in err and "--bogus" in err and "jsnake check --help" in err


def test_os_error_on_a_named_path_is_exit_2_without_traceback(tmp_path, capsys):
    # simulate --params FOLDER: the loader's IsADirectoryError used to escape as a traceback
    rc = main(["simulate", str(C_GENTLE), "--params", str(tmp_path)])
    assert rc == 2
    assert str(tmp_path) in one_error_line(stderr_without_traceback(capsys), "simulate")


def test_subprocess_has_no_traceback(tmp_path):
    bad = tmp_path / "garbage.json"
    bad.write_bytes(GARBAGE)
    proc = subprocess.run([sys.executable, "-m", "planner.cli", "preview", str(bad)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("jsnake preview: error: ")
    assert not (tmp_path / "garbage.png").exists()


def test_plan_given_where_a_problem_is_expected(plan_file, tmp_path, capsys):
    assert main(["check", str(plan_file)]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "check")
    assert "is a plan file, not a problem" in msg and f"jsnake check {C_GENTLE}" in msg
    assert main(["run", str(plan_file), "-o", str(tmp_path / "o")]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "run")
    assert "is a plan file, not a problem" in msg and f"jsnake execute {plan_file}" in msg
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- planner.fileio
@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_atomic_path_keeps_the_old_file_when_the_writer_fails(tmp_path, exc):
    from planner.fileio import atomic_path
    target = tmp_path / "out.png"
    target.write_bytes(b"old")
    with pytest.raises(exc), atomic_path(target) as tmp:
        Path(tmp).write_bytes(b"half")
        raise exc()                      # e.g. Ctrl-C in the middle of savefig
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.png"]


def test_atomic_write_text_replaces_with_the_ordinary_file_mode(tmp_path):
    from planner.fileio import atomic_write_text, file_mode
    target = tmp_path / "sub" / "a.md"
    target.parent.mkdir()
    target.write_text("old")
    atomic_write_text(target, "new ✓")
    assert target.read_text(encoding="utf-8") == "new ✓"
    assert target.stat().st_mode & 0o777 == file_mode()     # not mkstemp's 0600
    assert [p.name for p in target.parent.iterdir()] == ["a.md"]


def test_report_journal_with_non_object_records(tmp_path, capsys):
    # regression: a JSON list as a journal gave AttributeError inside hw.journal (exit 1)
    bad = tmp_path / "list.jsonl"
    bad.write_text("[1, 2, 3]\n")
    assert main(["report", str(bad), "-o", str(tmp_path / "r.png")]) == 2
    msg = one_error_line(stderr_without_traceback(capsys), "report")
    assert "record 1 is not a JSON object" in msg and str(bad) in msg
    assert not (tmp_path / "r.png").exists()
