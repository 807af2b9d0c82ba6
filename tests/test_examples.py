"""Every script in examples/ runs headless (MPLBACKEND=Agg, no display) as a subprocess
and produces what it promises."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


def run_example(path: Path, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONWARNINGS": "error::UserWarning"}
    env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, str(path), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_examples_exist_and_are_documented():
    names = {p.stem for p in EXAMPLES}
    assert {"plan_custom_channel", "compare_fjm_tendon_only", "execute_on_emulator"} <= names
    for p in EXAMPLES:
        text = p.read_text()
        assert text.startswith('"""') and "uv run python examples/" in text, p.name
        assert 'if __name__ == "__main__":' in text, p.name


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs_headless(path, tmp_path):
    args = (str(tmp_path),) if path.stem in ("plan_custom_channel", "execute_on_emulator") \
        else ()
    cp = run_example(path, *args)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "Traceback" not in cp.stderr
    out = cp.stdout
    if path.stem == "plan_custom_channel":
        assert "search: " in out and " exact " in out
        png = tmp_path / "j_channel.png"
        assert png.stat().st_size > 20_000
        plan = json.loads((tmp_path / "j_channel.plan.json").read_text())
        assert plan["problem"]["name"] == "j_channel"
        assert "checkpoints drawn: bend, exit" in out
    elif path.stem == "compare_fjm_tendon_only":
        assert "Tendon" in out and "ES1" in out
        for cp_name in ("bottom", "middle", "top"):
            assert cp_name in out
        assert "peak wall force, tendon-only / FJM-assisted:" in out
    elif path.stem == "execute_on_emulator":
        assert "completed:" in out
        journal = tmp_path / "c_gentle.journal.jsonl"
        recs = [json.loads(x) for x in journal.read_text().splitlines()]
        assert recs[0]["type"] == "header" and recs[-1]["type"] == "end"
        assert recs[-1]["status"] == "completed"
