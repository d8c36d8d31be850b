"""Open a saved ``.rrd`` with the default blueprint (``evperiscope view FILE.rrd``).

Native viewer when there is a display; otherwise a clear message pointing to
``--web``, which serves the recording and the web viewer on 127.0.0.1 only
(the rerun binary with ``--bind 127.0.0.1``, tracked and stopped as a process
group) and prints the URL.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..errors import InputError
from .server import RerunWebServer, ViewerError, exit_cleanly_on_signals, rerun_binary

RRD_MAGIC = (b"RRF2", b"RRF0", b"RRIS")


def check_rrd(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording not found: {p}")
    with p.open("rb") as f:
        head = f.read(4)
    if head not in RRD_MAGIC:
        raise InputError(f"{p} is not a Rerun recording (.rrd); record one with: evperiscope run SOURCE --rrd {p.stem}.rrd")
    return p


def has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def blueprint_files(rrd: Path, out_dir: Path) -> list[Path]:
    """One ``.rbl`` of the default blueprint per application id found in ``rrd``."""
    from .rerun_bridge import APP_ID, recording_application_ids, write_blueprint

    try:
        app_ids = recording_application_ids(rrd) or [APP_ID]
    except Exception:  # noqa: BLE001 - unreadable footer: fall back to our own id
        app_ids = [APP_ID]
    return [write_blueprint(out_dir / f"blueprint_{i}.rbl", a) for i, a in enumerate(dict.fromkeys(app_ids))]


def open_recording(path: str | Path, *, web: bool = False, web_port: int = 0, grpc_port: int = 0,
                   blueprint: bool = True, wait: bool = True, stream=None):
    """Open ``path`` in the Rerun viewer with the default blueprint.

    ``web=False``: the native viewer (needs a display); returns its exit code.
    ``web=True``: serve on 127.0.0.1 and print the URL; with ``wait`` block
    until Ctrl-C and stop the server, else return the running
    :class:`~evperiscope.viz.server.RerunWebServer` (the caller stops it).
    """
    stream = stream or sys.stdout
    rrd = check_rrd(path)
    tmp = Path(tempfile.mkdtemp(prefix="evp-view-"))
    files = [str(rrd)] + ([str(p) for p in blueprint_files(rrd, tmp)] if blueprint else [])
    if not web:
        if not has_display():
            raise ViewerError(f"no display found (DISPLAY / WAYLAND_DISPLAY unset) to open the native viewer; "
                              f"use: evperiscope view {path} --web  (serves it on http://127.0.0.1 and prints the URL)")
        exit_cleanly_on_signals()
        proc = subprocess.Popen([rerun_binary(), *files], start_new_session=True)
        try:
            return proc.wait()
        except KeyboardInterrupt:
            return 130
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=10)
            shutil.rmtree(tmp, ignore_errors=True)
    srv = RerunWebServer(files, web_port=web_port, grpc_port=grpc_port).start()
    print(f"Rerun web viewer for {rrd.name}: {srv.url}", file=stream, flush=True)
    if not wait:
        return srv
    print("(serving on 127.0.0.1 only; Ctrl-C to stop)", file=stream, flush=True)
    try:
        while srv.running:
            time.sleep(0.5)
        return 1  # the server exited on its own
    except KeyboardInterrupt:
        return 0
    finally:
        srv.stop()
        shutil.rmtree(tmp, ignore_errors=True)
