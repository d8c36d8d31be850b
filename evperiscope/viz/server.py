"""A Rerun web viewer on 127.0.0.1, as a tracked subprocess.

``rr.serve_grpc()`` / ``rr.serve_web_viewer()`` bind every interface and take
no host argument, so EVPeriscope runs the ``rerun`` binary with
``--bind 127.0.0.1`` instead: it hosts both the gRPC proxy and the web viewer
(its assets are embedded in the binary: no internet needed). The binary is
started directly (not through the ``rerun`` console script, which would be
a second process) in its own process group, and :meth:`RerunWebServer.stop`
kills that whole group, so nothing is orphaned: also when the Python process
is ended by SIGTERM / SIGHUP (``kill``, ``timeout``, a closed terminal), which
:func:`exit_cleanly_on_signals` turns into ``SystemExit`` so that ``finally``
blocks and ``atexit`` run (the default action would leave the viewer running).
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path
from urllib.parse import quote

from ..errors import EVPeriscopeError

LOOPBACK = "127.0.0.1"
_GRPC_RE = re.compile(r"Listening for gRPC connections on ([0-9.]+):(\d+)")
_WEB_RE = re.compile(r"Hosting a web-viewer at http://([0-9.]+):(\d+)")
_PROXY_IN_URL_RE = re.compile(r"url=rerun%2Bhttps?%3A%2F%2F[^%\s]+%3A(\d+)%2Fproxy")


class ViewerError(EVPeriscopeError):
    """The Rerun viewer could not be started."""


def rerun_binary() -> str:
    """Path of the native ``rerun`` executable shipped with rerun-sdk (no rerun import)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.is_file():
            return str(exe)
    raise ViewerError("the rerun viewer binary was not found (is rerun-sdk installed?)")


def _raise_exit(signum, _frame) -> None:
    raise SystemExit(128 + signum)


def exit_cleanly_on_signals() -> None:
    """SIGTERM and SIGHUP raise ``SystemExit`` in the main thread (only where their handler is the
    default one, and only when called from the main thread), so the servers started here are stopped."""
    import threading as _th

    if _th.current_thread() is not _th.main_thread():
        return
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and signal.getsignal(sig) == signal.SIG_DFL:
            signal.signal(sig, _raise_exit)


def viewer_url(web_port: int, grpc_port: int, host: str = LOOPBACK) -> str:
    """The web viewer page that connects to the gRPC proxy."""
    proxy = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={quote(proxy, safe='')}"


class RerunWebServer:
    """``rerun --serve-web --bind 127.0.0.1`` in its own process group.

    ``files`` (an .rrd, an .rbl blueprint) are served as they are; without
    files the server is a proxy that SDKs stream to (:attr:`grpc_url`).
    Ports 0 let the OS choose; the chosen ones are read from the server's log.
    """

    def __init__(self, files: list[str | Path] | None = None, *, grpc_port: int = 0, web_port: int = 0,
                 host: str = LOOPBACK, memory_limit: str = "25%", startup_timeout_s: float = 20.0) -> None:
        self.files = [str(f) for f in (files or [])]
        self.host = host
        self.grpc_port: int | None = grpc_port or None
        self.web_port: int | None = web_port or None
        self._req = (grpc_port, web_port)
        self.memory_limit = memory_limit
        self.startup_timeout_s = startup_timeout_s
        self.proc: subprocess.Popen | None = None
        self._log: list[str] = []
        self._ready = threading.Event()

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "RerunWebServer":
        cmd = [rerun_binary(), "--serve-web", "--bind", self.host, "--port", str(self._req[0]),
               "--web-viewer-port", str(self._req[1]), "--server-memory-limit", self.memory_limit,
               "--cors-allow-origin", f"http://{self.host}:*", *self.files]
        env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "info"), NO_COLOR="1")
        exit_cleanly_on_signals()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True, text=True,
                                     errors="replace")
        atexit.register(self.stop)
        threading.Thread(target=self._read_log, daemon=True, name="rerun-server-log").start()
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.1):
                return self
            if self.proc.poll() is not None:
                break
        tail = " | ".join(line.strip() for line in self._log[-3:])
        self.stop()
        raise ViewerError(f"the rerun web viewer did not start ({tail or 'no output'})")

    def _read_log(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.append(line)
            if len(self._log) > 200:
                del self._log[:100]
            m = _GRPC_RE.search(line)
            if m:
                self.grpc_port = int(m.group(2))
            m = _WEB_RE.search(line)
            if m:
                self.web_port = int(m.group(2))
                m = _PROXY_IN_URL_RE.search(line)
                if m and not self.grpc_port:
                    self.grpc_port = int(m.group(1))
            if self.web_port and self.grpc_port:
                self._ready.set()

    def stop(self) -> None:
        """Kill the server's whole process group (idempotent)."""
        p, self.proc = self.proc, None
        if p is None:
            return
        try:
            atexit.unregister(self.stop)
        except Exception:  # noqa: BLE001 - interpreter shutting down
            pass
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)
        if p.stdout is not None:
            p.stdout.close()

    def __enter__(self) -> "RerunWebServer":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ addresses
    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page to open in a browser."""
        if self.grpc_port:
            return viewer_url(self.web_port, self.grpc_port, self.host)
        return f"http://{self.host}:{self.web_port}/"

    def log_text(self) -> str:
        return "".join(self._log)
