"""``evperiscope bench fuzz``: mutated recordings through ``info`` and ``run``, outcomes counted.

For every format a small valid file is made (:mod:`.fuzz_samples`); case
``k`` of base seed ``S`` has the case seed ``S * 1_000_000 + k`` and mutates
that file once (:mod:`.fuzz_mutate`). The mutated file goes through
``evperiscope info FILE`` and ``evperiscope run FILE --export-tum OUT`` in a
worker process (:mod:`.fuzz_worker`: imports once, runs the command line's
``main(argv)`` case after case) under a memory cap (RLIMIT_AS: the worker's
peak after running every clean file, plus ``headroom_mb``) and a per-command
timeout. Each command's outcome is one of

* ``clean``: exit 0, no warning; ``warning``: exit 0 with a ``warning:`` line;
* ``error``: a non-zero exit without a traceback (the one-line error);
* ``traceback``: an exception escaped (or a traceback was printed);
* ``hang``: no answer within the timeout (the worker is killed);
* ``crash``: the process was killed by a signal (segfault, C++ abort);
* ``balloon``: an allocation hit the memory cap (MemoryError, bad_alloc).

A worker is restarted after a hang, crash or balloon, and when a case left a
thread running or its memory crept up.
"""

from __future__ import annotations

import json
import os
import queue
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..report import Report
from .fuzz_mutate import mutate
from .fuzz_samples import EXTENSIONS, FORMATS, make_samples

OUTCOMES = ("clean", "warning", "error", "traceback", "hang", "crash", "balloon")
BAD = ("traceback", "hang", "crash", "balloon")
COMMANDS = ("info", "run")
_MEM_LINE = re.compile(r"^[\w.]*(MemoryError|bad_alloc)\b", re.M)  # an exception line of a traceback
_MEM_WORDS = ("MemoryError", "bad_alloc", "Cannot allocate memory", "out of memory")


@dataclass
class Case:
    """One command on one mutated file, and what it gave."""

    format: str
    command: str
    case_seed: int
    mutation: str
    outcome: str
    rc: int | None
    last_line: str
    seconds: float


@dataclass
class FuzzResult:
    """Counts per format and command, every non-clean-or-error case, the clean baseline."""

    n: int
    seed: int
    counts: dict[str, dict[str, Counter]] = field(default_factory=dict)
    failures: list[Case] = field(default_factory=list)
    baseline: dict[str, dict[str, str]] = field(default_factory=dict)
    cap_bytes: int = 0
    wall_s: float = 0.0
    restarts: Counter = field(default_factory=Counter)  # worker restarts by reason, format and command
    seconds: dict[tuple[str, str], float] = field(default_factory=dict)  # summed per (format, command)

    def bad(self, fmt: str | None = None) -> dict[str, int]:
        """Counts of the bad outcomes (of one format, or all), summed over the commands."""
        tot: Counter = Counter()
        for f, per in self.counts.items():
            if fmt is None or f == fmt:
                for c in per.values():
                    tot.update({k: v for k, v in c.items() if k in BAD})
        return dict(tot)


def case_seed(seed: int, k: int) -> int:
    return int(seed) * 1_000_000 + int(k)


def _argv(command: str, path: Path, folder: Path) -> list[str]:
    if command == "info":
        return ["info", str(path)]
    return ["run", str(path), "--export-tum", str(folder / "out.txt"), "--no-progress"]


def _last_line(text: str) -> str:
    """The last line that is not a warning (the error or the exception), else the last line."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    keep = [ln for ln in lines if not ln.startswith("warning:")] or lines
    return keep[-1][:300] if keep else ""


def _hang_place(text: str) -> str:
    """The innermost frame of the main thread (listed last) in a faulthandler dump: ``file:line in function``."""
    blocks = re.split(r"^(?:Current thread|Thread) 0x[0-9a-f]+ \(most recent call first\):$", text, flags=re.M)
    m = re.search(r'File "([^"]+)", line (\d+) in (\S+)', blocks[-1]) if len(blocks) > 1 else None
    return f"{Path(m.group(1)).name}:{m.group(2)} in {m.group(3)}" if m else "no Python stack dumped"


def classify(answer: dict, stderr: str) -> str:
    """The outcome of one command from the worker's answer and the command's stderr."""
    if answer.get("hang"):
        return "hang"
    if answer.get("signal"):
        return "balloon" if any(w in stderr for w in _MEM_WORDS) else "crash"
    if answer.get("memory"):
        return "balloon"
    if "Traceback (most recent call last)" in stderr or answer.get("exc"):
        return "balloon" if _MEM_LINE.search(stderr) else "traceback"
    if answer.get("rc", 0) != 0:
        return "error"
    if any(ln.startswith("warning:") or "Warning:" in ln for ln in stderr.splitlines()):
        return "warning"
    return "clean"


class _Worker:
    """One worker process and its folder (the case file, the case's stdout / stderr)."""

    def __init__(self, folder: Path, warm: list[list[str]], cap: int | None, start_timeout_s: float = 300.0):
        self.dir = folder
        folder.mkdir(parents=True, exist_ok=True)
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        cfg = json.dumps({"warm": warm, "cap": cap})
        with open(folder / "worker.err", "wb") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "evperiscope.bench.fuzz_worker", cfg],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                         env=env, start_new_session=True)
        self.ready = self._answer(start_timeout_s)
        if not self.ready.get("ready"):
            tail = (folder / "worker.err").read_text(errors="replace")[-2000:]
            self.kill()
            raise RuntimeError(f"fuzz worker did not start: {self.ready}\n{tail}")

    def _answer(self, timeout_s: float) -> dict:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not ready:
            if self.proc.poll() is None:
                os.kill(self.proc.pid, signal.SIGUSR1)  # faulthandler dumps the stacks to the case's stderr
                time.sleep(0.5)
            self.kill()
            return {"hang": True}
        line = self.proc.stdout.readline()
        if not line:
            rc = self.proc.wait()
            return {"signal": -rc} if rc < 0 else {"rc": rc, "died": True}
        return json.loads(line)

    def request(self, req: dict, timeout_s: float) -> dict:
        try:
            self.proc.stdin.write((json.dumps(req) + "\n").encode())
            self.proc.stdin.flush()
        except BrokenPipeError:
            rc = self.proc.wait()
            return {"signal": -rc} if rc < 0 else {"rc": rc, "died": True}
        return self._answer(timeout_s)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f:
                f.close()


@dataclass
class _Options:
    timeout_s: float
    headroom: int
    keep: Path | None
    stop_after: int | None
    progress: bool


class _Run:
    """The shared state of one fuzz run: samples, cap, counts, the failing cases."""

    def __init__(self, samples: dict[str, Path], folder: Path, opts: _Options, result: FuzzResult):
        self.samples = samples
        self.data = {f: p.read_bytes() for f, p in samples.items()}
        self.folder, self.opts, self.result = folder, opts, result
        self.lock = threading.Lock()
        self.base_threads = 0
        self.base_vm = 0
        self.errors: list[BaseException] = []  # a driver thread's failure (a worker that cannot start)

    def warm(self, formats) -> list[list[str]]:
        return [_argv(c, self.samples[f], self.folder) for f in formats for c in COMMANDS]

    def call(self, w: _Worker, fmt: str, command: str, path: Path, seed: int, what: str) -> tuple[_Worker, Case]:
        out, err = w.dir / "stdout.txt", w.dir / "stderr.txt"
        for f in (err, w.dir / "out.txt"):
            f.unlink(missing_ok=True)
        t0 = time.perf_counter()
        ans = w.request({"argv": _argv(command, path, w.dir), "out": str(out), "err": str(err)}, self.opts.timeout_s)
        dt = time.perf_counter() - t0
        stderr = err.read_text(errors="replace") if err.exists() else ""
        kind = classify(ans, stderr)
        last = _last_line(re.split(r"^(?:Fatal Python error|Current thread|Thread 0x)", stderr, flags=re.M)[0]) or \
            (f"killed by signal {ans['signal']}" if ans.get("signal") else "")
        if kind == "hang":
            last = f"no answer in {self.opts.timeout_s:g} s, at {_hang_place(stderr)}; after: {last}"
        elif kind == "crash":
            last = f"signal {ans['signal']} at {_hang_place(stderr)}; after: {last}"
        case = Case(fmt, command, seed, what, kind, ans.get("rc"), last, dt)
        why = kind if kind in ("hang", "crash", "balloon") else "exited" if not w.alive() else self._crept(ans)
        with self.lock:
            if seed >= 0:
                self.result.seconds[(fmt, command)] = self.result.seconds.get((fmt, command), 0.0) + dt
            if why:
                self.result.restarts[f"{why} ({fmt} {command})"] += 1
        if why:
            w.kill()
            w = _Worker(w.dir, self.warm([fmt]), self.result.cap_bytes)
        return w, case

    def _crept(self, ans: dict) -> str:
        if ans.get("threads", 0) > self.base_threads:
            return "thread left running"
        if ans.get("VmSize", 0) > self.base_vm + self.opts.headroom // 2:
            return "memory crept"
        return ""

    def record(self, cases: list[Case], fmt: str, path: Path) -> None:
        with self.lock:
            per = self.result.counts.setdefault(fmt, {c: Counter() for c in COMMANDS})
            for c in cases:
                per[c.command][c.outcome] += 1
                if c.outcome in BAD:
                    self.result.failures.append(c)
            if self.opts.keep and any(c.outcome in BAD for c in cases):
                self.opts.keep.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, self.opts.keep / f"{fmt}-{cases[0].case_seed}{EXTENSIONS[fmt]}")

    def stopped(self, fmt: str) -> bool:
        if self.opts.stop_after is None:
            return False
        with self.lock:
            return sum(self.result.bad(fmt).values()) >= self.opts.stop_after


def _drive(run: _Run, w: _Worker, todo: queue.Queue) -> None:
    """Take cases from ``todo`` until it is empty: mutate, run both commands, record."""
    try:
        while True:
            try:
                fmt, seed = todo.get_nowait()
            except queue.Empty:
                return
            if run.stopped(fmt):
                continue
            data, what = mutate(run.data[fmt], fmt, seed)
            path = w.dir / f"case{EXTENSIONS[fmt]}"
            path.write_bytes(data)
            cases = []
            for command in COMMANDS:
                w, case = run.call(w, fmt, command, path, seed, what)
                cases.append(case)
            run.record(cases, fmt, path)
            if run.opts.progress:
                print(f"{fmt} {seed}: " + ", ".join(c.outcome for c in cases), file=sys.stderr, flush=True)
    except BaseException as exc:  # noqa: BLE001 - handed to run_fuzz, which raises it
        run.errors.append(exc)
    finally:
        w.kill()


def _baseline(run: _Run, formats, folder: Path) -> _Worker:
    """The first worker: warmed on every clean file, the cap set from its peak, the clean outcomes."""
    w = _Worker(folder / "w0", run.warm(formats), None)
    run.result.cap_bytes = int(w.ready.get("VmPeak", 0)) + run.opts.headroom
    ans = w.request({"cap": run.result.cap_bytes}, 30.0)
    run.base_threads, run.base_vm = int(w.ready.get("threads", 0)), int(ans.get("VmSize", 0))
    for fmt in formats:
        for command in COMMANDS:
            w, case = run.call(w, fmt, command, run.samples[fmt], -1, "none (the clean file)")
            run.result.baseline.setdefault(fmt, {})[command] = case.outcome if case.outcome == "clean" else \
                f"{case.outcome}: {case.last_line}"
    ans = w.request({"cap": run.result.cap_bytes}, 30.0)  # a no-op that reports the settled figures
    run.base_vm = max(run.base_vm, int(ans.get("VmSize", 0)))
    return w


def run_fuzz(n: int = 100, formats=FORMATS, seed: int = 0, timeout_s: float = 20.0, headroom_mb: int = 1024,
             jobs: int = 1, keep: str | Path | None = None, stop_after: int | None = None,
             cases: list[int] | None = None, progress: bool = False) -> FuzzResult:
    """``n`` mutations per format of ``formats`` through ``info`` and ``run`` (or exactly the case
    seeds ``cases``); ``stop_after``: stop a format after that many bad outcomes."""
    formats = list(formats)
    seeds = list(cases) if cases is not None else [case_seed(seed, k) for k in range(int(n))]
    t0 = time.perf_counter()
    result = FuzzResult(n=len(seeds), seed=int(seed))
    opts = _Options(float(timeout_s), int(headroom_mb) << 20, Path(keep) if keep else None, stop_after, progress)
    with tempfile.TemporaryDirectory(prefix="evperiscope-fuzz-") as d:
        folder = Path(d)
        run = _Run(make_samples(folder / "samples", formats), folder, opts, result)
        first = _baseline(run, formats, folder)
        todo: queue.Queue = queue.Queue()
        for fmt in formats:
            for s in seeds:
                todo.put((fmt, s))
        workers = [first] + [_Worker(folder / f"w{k}", run.warm(formats), result.cap_bytes)
                             for k in range(1, max(1, int(jobs)))]
        threads = [threading.Thread(target=_drive, args=(run, w, todo), daemon=True) for w in workers]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if run.errors:
        raise run.errors[0]
    for fmt in formats:
        result.counts.setdefault(fmt, {c: Counter() for c in COMMANDS})
    result.failures.sort(key=lambda c: (formats.index(c.format), c.case_seed, COMMANDS.index(c.command)))
    result.wall_s = time.perf_counter() - t0
    return result


def report(n: int = 100, formats=FORMATS, seed: int = 0, timeout_s: float = 20.0, headroom_mb: int = 1024,
           jobs: int = 1, keep: str | Path | None = None, show: int = 20, cases: list[int] | None = None) -> Report:
    """:func:`run_fuzz` as a report: outcome counts per format and command, then the first failing
    case of each (format, command, outcome), at most ``show`` of them."""
    res = run_fuzz(n, formats, seed, timeout_s, headroom_mb, jobs, keep, cases=cases)
    rep = Report(f"evperiscope bench fuzz: {res.n} mutations per format, seed {seed}")
    tab = rep.table("outcomes per format and command", ["format", "command", "cases", *OUTCOMES, "mean_s"])
    for fmt, per in res.counts.items():
        for command, c in per.items():
            k = sum(c.values())
            tab.add(fmt, command, k, *(c.get(o, 0) for o in OUTCOMES), res.seconds.get((fmt, command), 0.0) / max(1, k))
    firsts: dict[tuple, Case] = {}
    for c in res.failures:
        firsts.setdefault((c.format, c.command, c.outcome), c)
    fail = rep.table("first failing case of each kind (reproduce: --formats FORMAT --case CASE_SEED --keep DIR)",
                     ["format", "command", "outcome", "case_seed", "mutation", "last stderr line"])
    for c in list(firsts.values())[:max(0, int(show))]:
        fail.add(c.format, c.command, c.outcome, c.case_seed, c.mutation, c.last_line)
    odd = {f: b for f, b in res.baseline.items() if any(v != "clean" for v in b.values())}
    if odd:
        rep.notes.append(f"clean files not clean (a harness or reader problem): {odd}")
    rep.notes.append(f"memory cap {res.cap_bytes / 2**20:.0f} MiB (the clean peak + {headroom_mb} MiB), "
                     f"timeout {timeout_s:g} s per command, {res.wall_s:.1f} s wall; worker restarts: "
                     + (", ".join(f"{v} {k}" for k, v in res.restarts.items()) or "none"))
    bad = res.bad()
    rep.notes.append("target: zero traceback / hang / crash / balloon; got " +
                     (", ".join(f"{v} {k}" for k, v in sorted(bad.items())) if bad else "none"))
    rep.data.update({"n": res.n, "seed": seed, "cap_bytes": res.cap_bytes, "wall_s": res.wall_s,
                     "restarts": dict(res.restarts), "baseline": res.baseline,
                     "counts": {f: {c: dict(v) for c, v in per.items()} for f, per in res.counts.items()},
                     "failures": [asdict(c) for c in res.failures]})
    return rep
