"""CLI tests of ``jsnake simulate`` (real subprocess-free calls of planner.cli.main)."""

from __future__ import annotations

import json
from pathlib import Path

from planner.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_json_has_the_design_shape(capsys):
    rc = main(["simulate", str(ROOT / "problems" / "c_gentle.toml"), "--mode", "tdcr",
               "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert out["mode"] == "tdcr" and out["strategy"] is None
    assert set(out["forces_mN"]) == {"bottom", "middle", "top"}
    for row in out["forces_mN"].values():
        assert set(row) == {"phase1", "phase2", "phase3"}
    # Table II shape: no segment passes the middle ring while the tip is below it
    assert out["forces_mN"]["middle"]["phase1"] is None
    assert {"lambda_ftl", "shape_deviation_pct", "tip_error_m"} <= set(out["metrics"])


def test_simulate_table_names_the_strategy(capsys):
    rc = main(["simulate", str(ROOT / "problems" / "s_sharp.toml"), "--strategy", "ES3"])
    txt = capsys.readouterr().out
    assert rc == 0
    assert "ES3" in txt and "middle" in txt and "lambda_FTL" in txt


def test_simulate_missing_file_is_bad_input(capsys, tmp_path):
    rc = main(["simulate", str(tmp_path / "nope.toml")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "not found" in err and "Traceback" not in err


def test_simulate_plan_without_cycles_is_bad_input(capsys, tmp_path):
    plan = tmp_path / "p.json"
    plan.write_text(json.dumps({"path": {"joints": []}}))
    rc = main(["simulate", str(plan)])
    assert rc == 2
    assert "cycles" in capsys.readouterr().err
