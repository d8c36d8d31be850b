"""Behaviour-unchanged check of a refactor: record the outputs of a fixed list of runs, compare two records.

    python tests/equivalence.py record OUT_DIR [--repo PATH]   # run the list, write OUT_DIR/manifest.json
    python tests/equivalence.py compare A_DIR B_DIR            # exit 1 and list what differs
    python tests/equivalence.py speed BEFORE_REPO [--repo PATH] # bench pipeline / viz of both, interleaved

The list: ``demo``; ``run`` on the two sample recordings and on simulated hover-0.5m / 2m / 6m (TUM and
centroid CSV exports, ``.rrd``); ``fly hover-2m`` (summary and ``.rrd``); ``eval pose`` at two altitudes.
A manifest holds the SHA-256 of every export and simulated recording, the entity / component / row
counts of every ``.rrd`` (chunking and wall-clock values excluded), and the printed summaries less their
timing fields. Record once on the commit before a change and once after, then compare.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

SAMPLES = ["hover-2m_0.2s.mcap", "hover-6m_0.6s.mcap"]
SIMULATED = {"hover-0.5m": 0.4, "hover-2m": 1.0, "hover-6m": 1.0}
TIMING_KEY = re.compile(r"(wall|_ms$|median_ms|realtime|elapsed|per_s|_s_per|duration_wall|warm|ms/win)")
RUN_FLAGS = ["--no-progress", "--image-every", "10"]


def _cli(repo: Path, args: list[str], cwd: Path) -> str:
    env = dict(os.environ, PYTHONPATH=str(repo))
    env.pop("EVPERISCOPE_NO_WARMUP", None)
    proc = subprocess.run([sys.executable, "-m", "evperiscope", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise SystemExit(f"evperiscope {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return proc.stdout


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def rrd_manifest(path: Path) -> dict[str, int]:
    """``entity|static|component`` -> total rows, summed over chunks (the batching is timing-dependent)."""
    from rerun.chunk import RrdReader

    rows: Counter[str] = Counter()
    pat = re.compile(r"^(\S+) rows=(\d+) static=(\w+) timelines=\[.*?\] cols=\[(.*)\]$")
    for line in RrdReader(str(path)).store().summary().splitlines():
        m = pat.match(line.strip())
        if m is None:
            continue
        entity, n, static, cols = m.group(1), int(m.group(2)), m.group(3), m.group(4)
        if entity.startswith("/__properties"):
            continue
        for col in (c.strip().strip("'") for c in cols.split(",")):
            if ":" in col:  # components only, timelines are implied
                rows[f"{entity}|{static}|{col}"] += n
    return dict(sorted(rows.items()))


def _strip_timing(obj):
    """``obj`` less its wall-clock fields: timing keys, and timing columns of printed tables."""
    if isinstance(obj, dict) and isinstance(obj.get("columns"), list) and isinstance(obj.get("rows"), list):
        keep = [i for i, c in enumerate(obj["columns"]) if not TIMING_KEY.search(str(c))]
        obj = dict(obj, columns=[obj["columns"][i] for i in keep],
                   rows=[[r[i] for i in keep] if isinstance(r, list) else r for r in obj["rows"]])
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if not TIMING_KEY.search(str(k))}
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    if isinstance(obj, float):
        return round(obj, 9) if obj == obj else "nan"  # NaN != NaN would differ from itself
    return obj


def _run_outputs(repo: Path, out: Path, name: str, bag: Path, man: dict) -> None:
    tum, csv, rrd = out / f"{name}.tum", out / f"{name}.csv", out / f"{name}.rrd"
    _cli(repo, ["run", str(bag), "--export-tum", str(tum), "--export-centroids", str(csv),
                "--rrd", str(rrd), *RUN_FLAGS], out)
    man[f"run {name} tum"] = _sha(tum)
    man[f"run {name} csv"] = _sha(csv)
    man[f"run {name} rrd"] = rrd_manifest(rrd)


def record(out: Path, repo: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    man: dict = {}
    demo = out / "demo.rrd"
    text = _cli(repo, ["demo", "--out", str(demo), "--duration", "1"], out)
    man["demo stdout"] = [ln for ln in text.splitlines() if "RMSE" in ln]
    man["demo est.tum"] = _sha(out / "demo.est.tum")
    man["demo rrd"] = rrd_manifest(demo)
    for s in SAMPLES:
        _run_outputs(repo, out, Path(s).stem, repo / "recordings" / s, man)
    for scenario, seconds in SIMULATED.items():
        bag = out / f"sim-{scenario}.mcap"
        _cli(repo, ["simulate", scenario, "--duration", str(seconds), "--seed", "0", "--out", str(bag),
                    "--no-progress"], out)
        man[f"simulate {scenario} mcap"] = _sha(bag)
        _run_outputs(repo, out, f"sim-{scenario}", bag, man)
    fly_rrd = out / "fly.rrd"
    text = _cli(repo, ["fly", "hover-2m", "--duration", "3", "--seed", "0", "--rrd", str(fly_rrd), "--json"], out)
    man["fly summary"] = _strip_timing(json.loads(text))
    man["fly rrd"] = rrd_manifest(fly_rrd)
    text = _cli(repo, ["eval", "pose", "--duration", "0.5", "--altitudes", "0.5", "2", "--json"], out)
    man["eval pose"] = _strip_timing(json.loads(text))
    (out / "manifest.json").write_text(json.dumps(man, indent=1, sort_keys=True))
    return man


def compare(a: Path, b: Path) -> list[str]:
    ma = _strip_timing(json.loads((a / "manifest.json").read_text()))
    mb = _strip_timing(json.loads((b / "manifest.json").read_text()))
    diffs = []
    for key in sorted(set(ma) | set(mb)):
        va, vb = ma.get(key), mb.get(key)
        if va == vb:
            continue
        if isinstance(va, dict) and isinstance(vb, dict):
            for k in sorted(set(va) | set(vb)):
                if va.get(k) != vb.get(k):
                    diffs.append(f"{key}: {k}: {va.get(k)!r} != {vb.get(k)!r}")
        else:
            diffs.append(f"{key}: {str(va)[:300]} != {str(vb)[:300]}")
    return diffs


SPEED_FIGURES = {
    ("pipeline", "1 Mev/s total ms"): ("1", "ours", "total", "median_ms"),
    ("pipeline", "1 Mev/s cpu ms"): ("1", "ours", "cpu", "median_ms"),
    ("pipeline", "20 Mev/s total ms"): ("20", "ours", "total", "median_ms"),
    ("pipeline", "20 Mev/s cpu ms"): ("20", "ours", "cpu", "median_ms"),
    ("viz", "pipeline alone s"): ("pipeline_s",),
    ("viz", "decimated logging s"): ("decimated_s",),
    ("viz", "pipeline cpu ms"): ("cpu_ms_per_window", "base"),
    ("viz", "full-rate cpu ms"): ("cpu_ms_per_window", "full"),
    ("viz", "decimated cpu ms"): ("cpu_ms_per_window", "dec"),
}
BENCH_ARGS = {"pipeline": ["--windows", "100", "--rates", "1", "20", "--no-baseline"],
              "viz": ["--duration", "1", "--map-frames", "0"]}


def speed(before: Path, after: Path, rounds: int) -> list[str]:
    """``bench pipeline`` and ``bench viz`` of two checkouts, alternated ``rounds`` times: medians, ratios."""
    got: dict[tuple[str, str, str], list[float]] = {}
    for r in range(rounds):
        order = [("before", before), ("after", after)][:: 1 if r % 2 == 0 else -1]
        for label, repo in order:
            for section, args in BENCH_ARGS.items():
                data = json.loads(_cli(repo, ["bench", section, "--json", *args], repo))["data"]
                for (sec, name), path in SPEED_FIGURES.items():
                    if sec == section:
                        v = data
                        for k in path:
                            v = v[k]
                        got.setdefault((label, sec, name), []).append(float(v))
    lines = [f"{'bench':<9}{'figure':<24}{'before':>10}{'after':>10}{'after/before':>14}"]
    for sec, name in SPEED_FIGURES:
        b = sorted(got[("before", sec, name)])[rounds // 2]
        a = sorted(got[("after", sec, name)])[rounds // 2]
        lines.append(f"{sec:<9}{name:<24}{b:>10.3f}{a:>10.3f}{a / b:>14.2f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--repo", type=Path, default=Path.cwd(), help="checkout to run (default: the current directory)")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    sp = sub.add_parser("speed")
    sp.add_argument("before", type=Path, help="checkout before the change")
    sp.add_argument("--repo", type=Path, default=Path.cwd(), help="checkout after (default: the current directory)")
    sp.add_argument("--rounds", type=int, default=3, help="alternated runs of each (median kept; default 3)")
    args = ap.parse_args(argv)
    if args.cmd == "speed":
        print("\n".join(speed(args.before.resolve(), args.repo.resolve(), args.rounds)))
        return 0
    if args.cmd == "record":
        man = record(args.out.resolve(), args.repo.resolve())
        print(f"recorded {len(man)} outputs in {args.out / 'manifest.json'}")
        return 0
    diffs = compare(args.a, args.b)
    for d in diffs:
        print(d)
    print("identical" if not diffs else f"{len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
