"""`evperiscope bench viz` runs end to end on a tiny recording and reports every figure (no timing asserted)."""

from __future__ import annotations

import argparse

from evperiscope.cli import bench_viz


def test_bench_viz_reports_every_figure():
    p = argparse.ArgumentParser()
    bench_viz.add_arguments(p)
    args = p.parse_args(["--scenario", "hover-2m", "--duration", "0.1", "--map-frames", "1"])
    rep = bench_viz.run(args)
    d = rep.data
    assert d["windows"] >= 19 and d["source"] == "simulated hover-2m"
    for k in ("pipeline_s", "full_rate_s", "decimated_s", "series_log_us", "series_columns_us"):
        assert d[k] > 0, k
    assert set(d["cpu_ms_per_window"]) == {"base", "full", "dec"}
    assert all(v > 0 for v in d["loop_cpu_ms_per_window"].values())
    reader = d["reader"]
    assert reader["thread"]["events"] > 10_000 and reader["thread"]["mev_s_cpu"] > 0
    assert d["image_costs"]["jpeg_kb"] > 1 and d["image_costs"]["mask_ms"] > 0
    mp = d["map_logging"]
    assert mp["+ map layer logging"]["tiles_per_frame"] > 0 and mp["+ map layer logging"]["rrd_mb"] > 0
    titles = " ".join(t.title for t in rep.tables)
    for word in ("event reader alone", "map logging", "image path", "Rerun SDK cost", "CPU time"):
        assert word in titles, word
