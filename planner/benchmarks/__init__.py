"""Benchmarks run by ``jsnake bench NAME``.

Each module ``planner.benchmarks.<name>`` defines::

    SUMMARY: str                         # one line for --help
    def add_arguments(parser) -> None    # its own flags (optional)
    def run(args, progress) -> str       # runs, returns the Markdown for bench/<name>.md

``progress(msg)`` prints a progress line to stderr.  Benchmarks quote medians
and spreads (the machines are noisy), never single timings.
"""

#: Benchmarks in the order ``jsnake bench all`` runs them.
NAMES = ("search", "mechanics", "plan", "hw", "twin")
