"""Benchmarks run by ``jsnake bench NAME``.

Each module ``planner.benchmarks.<name>`` defines::

    SUMMARY: str                         # one line for --help
    def add_arguments(parser) -> None    # its own flags (optional)
    def run(args, progress) -> str       # runs, returns the Markdown for bench/<name>.md

    def summary_lines() -> list[str]    # lines for bench/summary.md (optional)
    def cost_curve() -> list[dict]       # optional: points of cost against path length,
        # each {"length_mm": mm (or "n_slots"), "cost": median, "lo": .., "hi": ..
        # (spread), "cost_unit": "s" (default), "series": label (default: the module)};
        # `jsnake bench all` plots them to bench/cost_vs_length.png (planner.preview).

``progress(msg)`` prints a progress line to stderr.  Benchmarks quote medians
and spreads (the machines are noisy), never single timings.
"""

#: Benchmarks in the order ``jsnake bench all`` runs them.
NAMES = ("search", "mechanics", "plan", "plan-study", "hw", "twin")
