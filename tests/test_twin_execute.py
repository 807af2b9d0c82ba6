"""`jsnake execute PLAN --sensors twin`: the built-in emulator's checkpoint sensors read
the MuJoCo twin's replay of the plan (issue 8: "the emulator can take its force
readings from the twin, so that jsnake execute logs realistic sensor traces").

Real parts only: the real twin replay, the real emulator on a pseudo-terminal, the
real driver and journal.  C-Gentle tendon-only (the shortest paper replay, ~3 s).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("mujoco")

from cli_helpers import one_error_line, stderr_without_traceback  # noqa: E402

from planner.cli import main  # noqa: E402
from planner.commands.run import reference_plan  # noqa: E402
from planner.problem import load_problem  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tdcr_plan(tmp_path_factory):
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan = reference_plan(problem, mode="tdcr")
    plan["problem"]["file"] = str(ROOT / "problems" / "c_gentle.toml")
    f = tmp_path_factory.mktemp("twin_exec") / "plan.json"
    f.write_text(json.dumps(plan), encoding="utf-8")
    return f


def test_execute_logs_twin_sensor_readings(tdcr_plan, tmp_path):
    journal = tmp_path / "journal.jsonl"
    rc = main(["execute", str(tdcr_plan), "--sensors", "twin", "--time-scale", "0.005",
               "--journal", str(journal), "--quiet"])
    assert rc == 0
    recs = [json.loads(line) for line in journal.read_text().splitlines()]
    sens = [r["readings"] for r in recs if r.get("type") == "sensors"]
    assert len(sens) >= 5
    assert all(set(r) == {"bottom", "middle", "top"} for r in sens)
    assert all(v >= 0.0 for r in sens for v in r.values())
    # the twin's body presses the middle ring on C-Gentle tendon-only (bench/twin.md:
    # 147 / 220 mN in phases 2 / 3); without a sensor model the emulator reads nothing
    assert max(r["middle"] for r in sens) > 5.0


def test_execute_twin_sensors_need_the_built_in_emulator(tdcr_plan, capsys):
    rc = main(["execute", str(tdcr_plan), "--sensors", "twin", "--port", "/dev/null"])
    assert rc == 2
    line = one_error_line(stderr_without_traceback(capsys), "execute")
    assert "--sensors twin" in line and "--port" in line
