"""The fuzz worker: one interpreter that runs ``evperiscope.cli.main(argv)`` case after case.

Started by :mod:`evperiscope.bench.fuzz` with a JSON config as its argument
(``warm``: argvs run first, output discarded, so every lazy import and
compiled kernel is loaded; ``cap``: the RLIMIT_AS in bytes set after them).
It then reads one JSON request a line on stdin (``{"argv", "out", "err"}``,
or ``{"cap": bytes}``) and answers one JSON line on its original stdout:
the exit code the command line would give, the escaping exception's type
(and whether it is a MemoryError),
the live daemon threads and the memory figures of /proc/self/status.

Fidelity with a fresh ``evperiscope`` process: the case's stdout / stderr
file descriptors go to the files named (C++ output included); warnings
filters are restored after each case; an escaping exception is printed as
Python prints it and gives exit 1; non-daemon threads are joined as the
interpreter would at exit (a thread that never ends is a hang the parent
sees by its timeout); faulthandler writes a crash's stack, or on SIGUSR1 a
hang's, to the case's stderr.
"""

from __future__ import annotations

import json
import os
import signal
import sys


def _vm() -> dict[str, int]:
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in ("VmPeak", "VmSize", "VmHWM", "VmRSS"):
                    out[key] = int(rest.split()[0]) * 1024
    except OSError:
        pass
    return out


def _exit_code(code) -> int:
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def _join_threads() -> None:
    import threading

    for t in threading.enumerate():
        if t is not threading.main_thread() and not t.daemon:
            t.join()


def _call(main, argv: list[str], out: str, err: str, null: int) -> tuple[int, str | None, bool]:
    import traceback
    import warnings

    sys.stdout.flush()
    sys.stderr.flush()
    for path, fd in ((out, 1), (err, 2)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    exc, memory = None, False
    try:
        with warnings.catch_warnings():
            rc = int(main(argv) or 0)
    except SystemExit as e:
        rc = _exit_code(e.code)
    except BaseException as e:  # noqa: BLE001 - the process boundary: print it as the interpreter would
        traceback.print_exc()
        rc, exc, memory = 1, type(e).__name__, isinstance(e, MemoryError)
    _join_threads()
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(null, 1)
    os.dup2(null, 2)
    return rc, exc, memory


def _set_cap(cap: int) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (int(cap), int(cap)))


def _daemon_threads() -> int:
    """Live daemon threads but tqdm's monitor (it comes and goes with the progress bars)."""
    import threading

    return sum(1 for t in threading.enumerate() if t.daemon and t.is_alive() and t.name != "tqdm_monitor")


def worker_main(config: str) -> None:
    """Serve requests until stdin closes (see the module docstring)."""
    import faulthandler

    cfg = json.loads(config)
    res = os.fdopen(os.dup(1), "w", buffering=1)
    null = os.open(os.devnull, os.O_WRONLY)
    faulthandler.enable()
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the parent's "where are you?" before a kill
    from ..cli.main import main

    for argv in cfg.get("warm", []):
        _call(main, argv, os.devnull, os.devnull, null)
    if cfg.get("cap"):
        _set_cap(cfg["cap"])
    res.write(json.dumps({"ready": True, "threads": _daemon_threads(), **_vm()}) + "\n")
    for line in sys.stdin:
        req = json.loads(line)
        if "cap" in req:
            _set_cap(req["cap"])
            res.write(json.dumps({"cap": req["cap"], **_vm()}) + "\n")
            continue
        rc, exc, memory = _call(main, req["argv"], req["out"], req["err"], null)
        res.write(json.dumps({"rc": rc, "exc": exc, "memory": memory, "threads": _daemon_threads(), **_vm()}) + "\n")


if __name__ == "__main__":
    worker_main(sys.argv[1])
