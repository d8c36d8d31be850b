"""eval control's per-run JSONL records: --resume takes finished runs of the same protocol and reports over them."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from evperiscope.errors import InputError
from evperiscope.cli import eval_control as ev


def _args(tmp_path, **kw):
    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    a = p.parse_args([])
    a.results = str(tmp_path / "runs.jsonl")
    for k, v in kw.items():
        setattr(a, k, v)
    return a


def _landing(seed, error_m, touchdown=True, gains="wind", nan=0, hover=0):
    return {"kind": "landing", "scenario": "takeoff-land", "seed": seed, "gains": gains, "wind_mps": None,
            "duration_s": None, "track_s": 4.0, "mavlink": False, "skip_takeoff_render": False,
            "n_nan_commands": nan, "n_out_of_limit_commands": 0, "hover_latency_windows_max": hover,
            "track_losses": 0, "wall_s": 30.0, "final_state": "landed" if touchdown else "tracking",
            "touchdown": touchdown, "error_m": error_m if touchdown else float("nan"),
            "time_to_land_s": 8.7 if touchdown else float("nan"), "aborts": 0}


def test_resume_reports_over_the_recorded_runs_of_the_same_protocol_only(tmp_path):
    recs = [_landing(1000 + k, 0.01 * (k + 1)) for k in range(4)]  # 1, 2, 3, 4 cm
    recs[3] = _landing(1003, 0.0, touchdown=False, hover=1)
    other = _landing(1001, 0.5, gains="field")  # another protocol: never counted
    failed = {**_landing(1002, 0.0), "error": "RuntimeError: boom"}  # a crashed run: superseded below
    path = tmp_path / "runs.jsonl"
    lines = [json.dumps(r) for r in [recs[0], other, failed, recs[1], recs[2], recs[3]]]
    path.write_text("\n".join(lines) + "\n" + '{"kind": "landing", "se', encoding="utf-8")  # cut-off last line
    rep = ev.run(_args(tmp_path, part="landing", runs=4, resume=True))
    land = rep.data["landing"]
    assert land["runs"] == 4 and land["flown"] == 4
    assert land["success"] == 3 and land["touchdowns"] == 3
    assert math.isclose(land["median_error_m"], 0.02)
    assert math.isclose(land["max_error_m"], 0.03)
    assert rep.data["worst_hover_latency_windows"] == 1
    assert sorted(r["seed"] for r in rep.data["landing_runs"]) == [1000, 1001, 1002, 1003]
    assert "4 taken from --results" in rep.notes[0]


def test_resume_needs_a_results_file_and_a_corrupt_line_is_an_input_error(tmp_path):
    with pytest.raises(InputError):
        ev.run(_args(tmp_path, part="landing", runs=1, resume=True, results=None))
    (tmp_path / "runs.jsonl").write_text("not json\n" + json.dumps(_landing(1000, 0.01)) + "\n", encoding="utf-8")
    with pytest.raises(InputError):
        ev.run(_args(tmp_path, part="landing", runs=1, resume=True))
    with pytest.raises(InputError):
        ev.run(_args(tmp_path, part="landing", runs=1, jobs=0))


def test_report_only_flies_nothing_and_counts_the_missing_runs(tmp_path):
    path = tmp_path / "runs.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in [_landing(1000, 0.02), _landing(1002, 0.09)]) + "\n",
                    encoding="utf-8")
    rep = ev.run(_args(tmp_path, part="landing", runs=4, report_only=True))
    land = rep.data["landing"]
    assert land["runs"] == 4 and land["flown"] == 2 and land["success"] == 1
    assert math.isclose(land["success_rate"], 0.5)
    assert rep.tables[0].title.startswith("2 of 4 seeded")
    assert rep.tables[0].rows[0][-1] == "no"  # the target is never met with runs missing
    assert "0 landing runs" not in rep.notes[0] and "2 taken from --results" in rep.notes[0]


def test_the_command_line_defaults_are_the_protocol_defaults():
    import dataclasses

    from evperiscope.eval.control import ControlProtocol

    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    a = p.parse_args([])
    assert {f.name: getattr(a, f.name) for f in dataclasses.fields(ControlProtocol)} == \
        dataclasses.asdict(ControlProtocol())
