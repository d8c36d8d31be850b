"""``evperiscope bench [SECTION]``: benchmarks as a report (all sections when none is named)."""

from ._sections import register_sectioned

SECTIONS = ["io", "sim", "pipeline", "viz", "mapping", "soak", "fuzz"]


def register(sub) -> None:
    register_sectioned(sub, "bench", "evperiscope.bench", SECTIONS,
                       "measure speed and memory; prints a report", run_all=True)
