"""Compare FJM-assisted and tendon-only operation on a bundled paper channel.

Loads ``problems/s_sharp.toml`` (the paper's two-section S channel at the 15 deg
maximum bend), takes its designed bends (the channel's centre line in segments),
simulates the FTL execution with the quasi-static mechanics model in both modes
(``planner.mechanics.simulate``) and prints the paper-style force table (Table II
layout) and the metrics side by side.

    uv run python examples/compare_fjm_tendon_only.py [PROBLEM.toml]
"""

from __future__ import annotations

import sys
from pathlib import Path

from planner import kinematics, metrics, units
from planner.mechanics import simulate
from planner.problem import load_problem

HERE = Path(__file__).resolve().parent


def main(problem_file: Path) -> int:
    problem = load_problem(problem_file)
    bends, directions = kinematics.signed_to_bends(problem.reference_bends())
    fjm = simulate(problem, bends, directions, mode="fjm", strategy="ES1")
    tdcr = simulate(problem, bends, directions, mode="tdcr", strategy=None)
    print(f"{problem.name}: {len(bends)} joints, designed bends up to "
          f"{units.rad_to_deg(float(bends.max())):.0f} deg")
    print(metrics.render_table({"Tendon": tdcr.forces, "ES1": fjm.forces}))
    print()
    for label, p in (("tendon-only", tdcr), ("FJM-assisted", fjm)):
        m = p.metrics
        print(f"{label:>13}: status {p.status}, peak wall force "
              f"{units.n_to_mn(m['peak_wall_force_n']):.1f} mN, mean "
              f"{units.n_to_mn(m['mean_wall_force_n']):.1f} mN, lambda_FTL "
              f"{m['lambda_ftl']:.2f}, shape deviation {m['shape_deviation_pct']:.1f} %, "
              f"tip error {units.m_to_mm(m['tip_error_m']):.1f} mm")
    ratio = tdcr.metrics["peak_wall_force_n"] / max(fjm.metrics["peak_wall_force_n"], 1e-12)
    print(f"peak wall force, tendon-only / FJM-assisted: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    default = HERE.parent / "problems" / "s_sharp.toml"
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else default))
