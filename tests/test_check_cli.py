"""``jsnake check``: every shipped problem accepted, every malformed one rejected (exit 2)."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from planner.cli import main

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = sorted((ROOT / "problems").glob("*.toml"))
ALL_BAD = sorted((ROOT / "problems" / "bad").glob("*.toml"))
#: malformed files (the loader rejects them), marked "# expect: <message fragment>"
BAD = [p for p in ALL_BAD if re.search(r"^# expect: ", p.read_text(), re.M)]
#: valid files that no plan can solve (engineer S's diagnose cases), "# expect (jsnake plan"
INFEASIBLE = [p for p in ALL_BAD if p.read_text().startswith("# expect (jsnake plan")]


def _expect(path: Path) -> list[str]:
    return re.findall(r"^# expect2?: (.*)$", path.read_text(), re.M)


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_check_accepts_shipped_problem(path, capsys):
    assert main(["check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert f"{path}: OK" in out
    for word in ("route", "narrowest", "tightest", "checkpoints", "goal"):
        assert word in out


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_check_rejects_bad_problem(path, capsys):
    assert main(["check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith("jsnake check: error: ")
    for frag in _expect(path):
        assert frag in err
    assert "Traceback" not in err and err.count("\n") == 1


def test_every_bad_file_is_classified():
    assert len(BAD) >= 20
    assert set(BAD) | set(INFEASIBLE) == set(ALL_BAD)


@pytest.mark.parametrize("path", INFEASIBLE, ids=lambda p: p.stem)
def test_check_accepts_but_warns_about_infeasible_problem(path, capsys):
    """Valid files the planner cannot solve: check exits 0 and names the problem."""
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{path}: OK" in out and "warning:" in out


def test_check_free_width_beside_an_off_centre_obstacle(capsys):
    """infeasible_narrow: a 10 mm sphere pressing into a 20 mm tube leaves a 14 mm gap."""
    path = ROOT / "problems" / "bad" / "infeasible_narrow.toml"
    if path not in INFEASIBLE:
        pytest.skip("engineer S's infeasible_narrow.toml is not present")
    assert main(["check", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["files"][0]["summary"]
    assert s["narrowest"]["width_mm"] == pytest.approx(14.0, abs=0.05)
    assert s["narrowest"]["ok"] is False


def test_check_json_summary_of_c_gentle(capsys):
    assert main(["check", str(ROOT / "problems" / "c_gentle.toml"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["ok"] is True and len(data["files"]) == 1
    s = data["files"][0]["summary"]
    assert s["dim"] == 2 and s["bend_mode"] == "gentle" and s["bend_limit_deg"] == 10.0
    assert s["robot"]["segment_count"] == 12 and s["robot"]["diameter_mm"] == 15.0
    # the 20 mm tube is the narrowest, 20 - (15 + 2 x 0.5) = 4 mm spare
    assert s["narrowest"]["width_mm"] == pytest.approx(20.0, abs=0.01)   # search resolution
    assert s["narrowest"]["spare_mm"] == pytest.approx(4.0, abs=0.01)
    # tightest turn = heading change over 15 mm of the 87.725 mm arc
    assert s["tightest_turn"]["deg_per_joint"] == pytest.approx(
        math.degrees(15.0 / 87.725), abs=0.01)
    assert s["tightest_turn"]["ok"] is True
    assert [c["name"] for c in s["checkpoints"]] == ["bottom", "middle", "top"]
    assert s["route_length_mm"] == pytest.approx(182.5, abs=0.01)
    assert s["goal"]["tip_clearance_mm"] == pytest.approx(2.5, abs=1e-6)
    assert s["warnings"] == []
    assert s["paper"] == {"scenario": "C-Gentle", "figure": "Fig. 4, Table II"}


def test_check_reports_narrowing_by_an_obstacle(tmp_path, capsys):
    """The narrowest point includes obstacles; a route longer than the robot warns."""
    text = """
format = "jsnake-problem/1"
name = "narrowed"
dim = 2
bend_mode = "gentle"
[entry]
position_mm = [0.0, 0.0]
direction = [1.0, 0.0]
[[channel]]
inner_diameter_mm = 20.0
  [[channel.pieces]]
  kind = "straight"
  length_mm = 250.0
[[obstacle]]
shape = "sphere"
center_mm = [100.0, 13.0]
radius_mm = 5.0
[goal]
at_end = true
tolerance_mm = 2.0
"""
    f = tmp_path / "narrowed.toml"
    f.write_text(text)
    assert main(["check", str(f), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["files"][0]["summary"]
    # the sphere reaches 8 mm above the axis: the widest ball beside it spans from the
    # wall at -10 mm to the sphere at +8 mm, 18 mm, centred 1 mm below the axis at s = 100
    assert s["narrowest"]["width_mm"] == pytest.approx(18.0, abs=0.01)
    assert s["narrowest"]["s_mm"] == pytest.approx(100.0, abs=0.5)
    assert s["narrowest"]["position_mm"] == pytest.approx([100.0, -1.0, 0.0], abs=0.05)
    assert s["narrowest"]["ok"] is True
    assert any("longer than the robot" in w for w in s["warnings"])


def test_check_reports_turn_beyond_the_gentle_limit(tmp_path, capsys):
    """The C-Sharp channel (14.33 deg per 15 mm) is fine in sharp mode, too tight for gentle."""
    src = ROOT / "problems" / "c_sharp.toml"
    assert main(["check", str(src), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["files"][0]["summary"]
    assert s["tightest_turn"]["deg_per_joint"] == pytest.approx(math.degrees(15 / 59.955),
                                                                abs=0.01)
    assert s["tightest_turn"]["ok"] is True and s["warnings"] == []
    gentle = tmp_path / "c_sharp_gentle.toml"
    gentle.write_text(src.read_text().replace('bend_mode = "sharp"', 'bend_mode = "gentle"'))
    assert main(["check", str(gentle)]) == 0
    out = capsys.readouterr().out
    assert "exceeds the gentle limit but not the robot's maximum 15 deg" in out
    assert "warning:" in out


def test_check_multiple_files_mixed(capsys):
    good = ROOT / "problems" / "s_gentle.toml"
    bad = ROOT / "problems" / "bad" / "negative_radius.toml"
    assert main(["check", str(good), str(bad)]) == 2
    out, err = capsys.readouterr()
    assert f"{good}: OK" in out
    assert "radius_mm" in err


def test_check_missing_file(capsys):
    assert main(["check", "no/such/file.toml"]) == 2
    assert "no such problem file" in capsys.readouterr().err


def test_check_json_reports_errors(capsys):
    bad = ROOT / "problems" / "bad" / "unknown_key.toml"
    assert main(["check", "--json", str(bad)]) == 2
    data = json.loads(capsys.readouterr().out)
    assert data["ok"] is False
    assert "Did you mean 'radius_mm'?" in data["files"][0]["error"]


def test_check_help(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["check", "--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    assert "narrowest" in out and "--json" in out and "FILE" in out


def test_check_as_subprocess_has_no_traceback():
    """The real console script: exit 2 and a one-paragraph message on a bad file."""
    uv = shutil.which("uv")
    cmd = ([uv, "run", "--no-sync", "jsnake"] if uv else [sys.executable, "-m", "planner.cli"])
    bad = ROOT / "problems" / "bad" / "too_narrow.toml"
    res = subprocess.run(cmd + ["check", str(bad)], capture_output=True, text=True, cwd=ROOT,
                         timeout=120)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "expected at least the robot diameter 15 mm" in res.stderr
    good = subprocess.run(cmd + ["check", str(ROOT / "problems" / "borescope_3d.toml")],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert good.returncode == 0, good.stderr
    assert "borescope_3d.toml: OK" in good.stdout


@pytest.mark.parametrize("make, fragment", [
    (lambda d: d / "missing_dir", "no such problem file"),
    (lambda d: d, "is a directory"),
    (lambda d: Path("/dev/zero"), "not a regular file"),
    (lambda d: (d / "bin.toml", (d / "bin.toml").write_bytes(bytes(range(256))))[0],
     "not a text (UTF-8) file"),
    (lambda d: (d / "big.toml", (d / "big.toml").write_text(
        (ROOT / "problems" / "c_gentle.toml").read_text().replace(
            "margin_mm = 0.5", "margin_mm = 1" + "0" * 400)))[0],
     "field 'margin_mm' is an integer of 401 digits"),
    (lambda d: (d / "nan.toml", (d / "nan.toml").write_text(
        (ROOT / "problems" / "c_gentle.toml").read_text().replace(
            "signed_bends_deg = [0, 0,", "signed_bends_deg = [nan, 0,")))[0],
     "field 'reference.signed_bends_deg' is [nan, 0"),
])
def test_check_nasty_inputs_exit_2_with_one_line(tmp_path, capsys, make, fragment):
    path = make(tmp_path)
    assert main(["check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("jsnake check: error: ")
    assert fragment in err and err.count("\n") == 1 and "Traceback" not in err
