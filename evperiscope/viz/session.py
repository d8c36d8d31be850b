"""What ``--rrd`` / ``--serve`` / ``--tune`` / ``--image-every`` turn into: a list of observers.

``build_observers`` is the one entry point the run loops' command lines call
(lazily, only when one of those flags is used). It starts what is asked for on
127.0.0.1 only, prints the URLs on stderr, and returns observers whose
``close()`` flushes the recording and stops every server it started (the
Rerun web viewer's whole process group, the viser server). When stdin is a
terminal, the session first waits for Enter so the viewer / panel can still be
looked at after a short run (``hold=False`` to never wait).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from ..observe import Observer

DEFAULT_IMAGE_EVERY = 1


class _SessionEnd(Observer):
    """Last observer of a session: optionally waits, then stops the servers."""

    def __init__(self, stoppables: list, urls: list[str], hold: bool, stream) -> None:
        self.stoppables = stoppables
        self.urls = urls
        self.hold = hold
        self.stream = stream

    def close(self) -> None:
        try:
            if self.hold and self.stoppables:
                print("evperiscope: run finished; still serving " + ", ".join(self.urls)
                      + " - press Enter to stop", file=self.stream, flush=True)
                try:
                    sys.stdin.readline()
                except (KeyboardInterrupt, EOFError, OSError):
                    pass
        finally:
            for s in self.stoppables:
                s.stop()


def build_observers(rrd: str | Path | None = None, serve: bool = False, tune: bool = False,
                    image_every: int | None = None, camera: Any = None, config: Any = None,
                    control: Any = None, name: str | None = None, *, hold: bool | None = None,
                    tune_port: int = 0, save_path: str | Path | None = None,
                    stream=None) -> list[Observer]:
    """Observers for a run: a Rerun recording (file and / or live viewer) and a tuning panel.

    rrd: save a recording there (opens with the default blueprint).
    serve: start a Rerun web viewer on 127.0.0.1 and stream the run to it (URL printed).
    tune: start the viser tuning panel on 127.0.0.1 (URL printed); needs ``control``.
    image_every: log decay / mask images every N windows (default 1 = every window).
    hold: wait for Enter before stopping the servers at the end (default: when stdin is a terminal).
    """
    stream = stream or sys.stderr
    if image_every is not None and int(image_every) < 1:
        from ..errors import InputError

        raise InputError(f"--image-every must be >= 1, got {image_every}")
    every = int(image_every) if image_every is not None else DEFAULT_IMAGE_EVERY
    observers: list[Observer] = []
    stoppables: list = []
    urls: list[str] = []
    bridge = None
    try:
        if rrd is not None or serve:
            from .rerun_bridge import RerunObserver

            grpc_url = None
            if serve:
                from .server import RerunWebServer

                srv = RerunWebServer().start()
                stoppables.append(srv)
                grpc_url = srv.grpc_url
                urls.append(srv.url)
                print(f"evperiscope: Rerun web viewer at {srv.url}", file=stream, flush=True)
            bridge = RerunObserver(rrd, grpc_url=grpc_url, image_every=every, name=name)
            observers.append(bridge)
            if rrd is not None:
                print(f"evperiscope: recording to {rrd} (open with: evperiscope view {rrd})", file=stream, flush=True)
        if tune:
            from .tuning_panel import TuningPanel

            panel = TuningPanel(config, control, port=tune_port, camera=camera, bridge=bridge,
                                stop_on_close=False,
                                **({"save_path": save_path} if save_path is not None else {}))
            stoppables.append(panel)
            urls.append(panel.url)
            observers.append(panel)
            print(f"evperiscope: tuning panel at {panel.url}", file=stream, flush=True)
    except BaseException:
        for s in stoppables:
            s.stop()
        raise
    if hold is None:
        hold = bool(stoppables) and sys.stdin is not None and sys.stdin.isatty()
    if stoppables:
        observers.append(_SessionEnd(stoppables, urls, bool(hold), stream))
    return observers
