"""Mutated files of every format through ``info`` and ``run``: no traceback, hang, crash or balloon.

One fuzz run (``evperiscope.bench.fuzz.run_fuzz``, seed 0, ``N`` cases per
format, two workers) is shared by the per-format checks; a format stops at
its first bad outcome so a failing one costs little.
"""

from __future__ import annotations

import pytest

from evperiscope.bench.fuzz import BAD, classify, run_fuzz
from evperiscope.bench.fuzz_mutate import KINDS, mutate
from evperiscope.bench.fuzz_samples import FORMATS

N = 50


@pytest.fixture(scope="module")
def fuzzed():
    return run_fuzz(N, FORMATS, seed=0, timeout_s=10.0, jobs=2, stop_after=1)


@pytest.mark.parametrize("fmt", FORMATS)
def test_mutated_files_give_no_traceback_hang_crash_or_balloon(fuzzed, fmt):
    assert fuzzed.baseline[fmt] == {"info": "clean", "run": "clean"}
    first = [c for c in fuzzed.failures if c.format == fmt][:1]
    assert fuzzed.bad(fmt) == {}, f"first bad case: {first}"
    assert sum(sum(c.values()) for c in fuzzed.counts[fmt].values()) == 2 * N


def test_mutations_are_seeded_and_every_kind_changes_the_file():
    data = bytes(range(256)) * 64
    assert mutate(data, "hdf5", 7) == mutate(data, "hdf5", 7)
    assert mutate(data, "hdf5", 7) != mutate(data, "hdf5", 8)
    for kind in KINDS:
        out, what = mutate(data, "mcap-array", 3, kind)
        assert out != data and what.split(":")[0] in (kind, "int" if kind == "length" else kind), (kind, what)


def test_outcomes_follow_the_command_line_contract():
    assert classify({"rc": 0}, "12 windows\n") == "clean"
    assert classify({"rc": 0}, "warning: a.raw: truncated\n") == "warning"
    assert classify({"rc": 1}, "evperiscope info: error: not a recording\n") == "error"
    assert classify({"rc": 1, "exc": "KeyError"}, "Traceback (most recent call last):\nKeyError: 3\n") == "traceback"
    assert classify({"rc": 1, "exc": "_ArrayMemoryError", "memory": True}, "Traceback ...") == "balloon"
    assert classify({"hang": True}, "") == "hang"
    assert classify({"signal": 11}, "Fatal Python error: Segmentation fault\n") == "crash"
    assert classify({"signal": 6}, "terminate called after throwing an instance of 'std::bad_alloc'\n") == "balloon"


def test_bench_fuzz_refuses_an_unknown_format_in_one_line(capsys):
    from evperiscope.cli.main import main

    assert main(["bench", "fuzz", "3", "--formats", "mcap-array,zip"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown format 'zip'" in err[0]


def test_cases_found_at_a_thousand_per_format_stay_fixed():
    """Bad outcomes of the 1,000-per-format run, replayed by case seed (ROS 1: an empty op, no conn field)."""
    got = run_fuzz(0, ["ros1"], timeout_s=10.0, cases=[127, 473])
    assert got.bad("ros1") == {}, got.failures
