"""The one module that imports viser: a live tuning panel on 127.0.0.1.

:class:`TuningPanel` is an ``observe.Observer`` (it shows the current decay
image and mask, the time and the track state) with controls for the
parameters worth tuning live: tau, window length, threshold k, morphology
kernels, number of rotors, the PID gains (planar, vertical, yaw) and the
target setpoint; plus pause / single step / playback speed / seek for
recordings and a "save config" button.

Every change is validated with :func:`evperiscope.config.validate_value`
(the field's bounds) and, when the camera is known, the pipeline's own input
checks; a refused value is reverted in the panel and explained in its message
line. An accepted change makes a new frozen ``Config`` (``Config.replace``)
handed to ``RunControl.submit_config``: the run loop applies it between two
windows and calls every observer's ``on_config`` (the Rerun bridge logs it on
the pipeline's timeline). GUI callbacks run in viser's threads; nothing here
touches the pipeline directly.
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

from ..config import Config, field_info, save_config, validate_value
from ..errors import EVPeriscopeError
from ..observe import Frame, Observer, RunInfo
from .imaging import decay_rgb, decay_u8, mask_rgb

# (folder, section, field, label)
FIELDS: list[tuple[str, str, str, str]] = [
    ("Perception", "perception", "tau_ms", "tau (ms)"),
    ("Perception", "perception", "window_ms", "window (ms)"),
    ("Perception", "perception", "threshold_k", "threshold k (std)"),
    ("Perception", "perception", "open_kernel_px", "opening kernel (px)"),
    ("Perception", "perception", "dilate_kernel_px", "dilation kernel (px)"),
    ("Perception", "geometry", "n_rotors", "number of rotors"),
    ("PID planar", "control", "kp_xy", "kp xy"),
    ("PID planar", "control", "ki_xy", "ki xy"),
    ("PID planar", "control", "kd_xy", "kd xy"),
    ("PID vertical", "control", "kp_z", "kp z"),
    ("PID vertical", "control", "ki_z", "ki z"),
    ("PID vertical", "control", "kd_z", "kd z"),
    ("PID yaw", "control", "kp_yaw", "kp yaw"),
    ("PID yaw", "control", "ki_yaw", "ki yaw"),
    ("PID yaw", "control", "kd_yaw", "kd yaw"),
    ("Target (camera frame)", "control", "target_x_m", "x (m)"),
    ("Target (camera frame)", "control", "target_y_m", "y (m)"),
    ("Target (camera frame)", "control", "target_z_m", "z (m)"),
    ("Target (camera frame)", "control", "target_yaw_rad", "yaw (rad)"),
]
_STEPS = {"tau_ms": 0.5, "window_ms": 0.5, "threshold_k": 0.1, "open_kernel_px": 1, "dilate_kernel_px": 1,
          "n_rotors": 1}


class PanelError(EVPeriscopeError):
    """The tuning panel could not start."""


class TuningPanel(Observer):
    """A viser GUI that tunes a running pipeline through ``control`` (a ``runtime.RunControl``).

    ``host`` defaults to 127.0.0.1 (loopback only); ``port=0`` picks a free port
    (:attr:`url`). ``bridge`` (a ``RerunObserver``) gets a text line per request.
    """

    def __init__(self, config: Config, control: Any, host: str = "127.0.0.1", port: int = 0, *,
                 camera: Any = None, image_hz: float = 4.0, image_width: int = 320,
                 save_path: str | Path = "evperiscope_tuned.toml", bridge: Any = None,
                 stop_on_close: bool = True, verbose: bool = False) -> None:
        if control is None:
            raise PanelError("the tuning panel needs a RunControl to talk to the run loop")
        self.control = control
        self.camera = camera
        self.bridge = bridge
        self.image_period_s = 1.0 / max(float(image_hz), 0.1)
        self.image_width = int(image_width)
        self.stop_on_close = stop_on_close
        self._lock = threading.RLock()
        self._cfg: Config = config if config is not None else Config()
        self._reverting = False
        self._submitted: list[Config] = []  # configs sent to the run loop, not yet seen in on_config
        self._last_image_wall = 0.0
        self._t_first_us: int | None = None
        self._t_us: int | None = None
        self._window = 0
        self._track = "-"
        self._finished = False
        self.messages: list[str] = []
        self.refused: list[str] = []
        try:
            # viser prints a banner box on stdout whatever ``verbose`` says; the command line prints
            # its own one-line URL on stderr, so stdout stays clean unless asked
            with contextlib.redirect_stdout(sys.stdout if verbose else io.StringIO()):
                self.server = viser.ViserServer(host=host, port=int(port), label="EVPeriscope tuning",
                                                verbose=verbose)
        except OSError as exc:
            raise PanelError(f"cannot start the tuning panel on {host}:{port} ({exc.strerror or exc})") from None
        self.host = host
        self.port = int(self.server.get_port())
        self.handles: dict[tuple[str, str], Any] = {}
        self._build(save_path)

    # ------------------------------------------------------------ GUI
    def _build(self, save_path: str | Path) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False, show_share_button=False)
        main_panel = getattr(gui, "main_panel", None)
        if main_panel is not None and hasattr(main_panel, "dock_right"):
            main_panel.dock_right()
        # the canvas shows the current decay image and mask, large, side by side
        blank = np.zeros((240, 320, 3), np.uint8)
        sc = self.server.scene
        sc.set_up_direction("+y")
        self._scene_decay = sc.add_image("/decay", blank, 0.64, 0.48, format="jpeg", position=(-0.33, 0.0, 0.0))
        self._scene_mask = sc.add_image("/mask", blank, 0.64, 0.48, format="png", position=(0.33, 0.0, 0.0))
        sc.add_label("/decay_label", "decay image", position=(-0.33, 0.265, 0.0))
        sc.add_label("/mask_label", "mask", position=(0.33, 0.265, 0.0))
        ic = self.server.initial_camera
        ic.position, ic.look_at, ic.up = (0.0, 0.0, 0.95), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)
        gui.add_markdown("**EVPeriscope** live tuning: changes apply between two windows.")
        self._status = gui.add_markdown(
            "paused before the first window: **Resume** or **Single step**"
            if getattr(self.control, "paused", False) else "waiting for the first window")
        self._msg = gui.add_markdown("&nbsp;")

        with gui.add_folder("Playback"):
            paused = bool(getattr(self.control, "paused", False))
            self._pause = gui.add_button("Resume" if paused else "Pause", hint="pause / resume the run loop")
            self._step = gui.add_button("Single step", hint="process exactly one window (while paused)")
            self._speed = gui.add_number("speed (x real time)", float(getattr(self.control, "speed", 1.0)),
                                         step=0.25, hint="replay speed when pacing to real time; 0 = as fast as possible")
            self._seek_s = gui.add_number("seek to (s from start)", 0.0, step=0.5)
            self._seek = gui.add_button("Seek")
        self._pause.on_click(lambda _e: self._toggle_pause())
        self._step.on_click(lambda _e: self._do_step())
        self._speed.on_update(lambda _e: self._set_speed())
        self._seek.on_click(lambda _e: self._do_seek())

        with gui.add_folder("Images", expand_by_default=False):
            blank = np.zeros((240, 320, 3), np.uint8)
            self._img_decay = gui.add_image(blank, label="decay image", format="jpeg", jpeg_quality=80)
            self._img_mask = gui.add_image(blank, label="mask", format="png")

        folders: dict[str, Any] = {}
        for folder, sec, name, label in FIELDS:
            if folder not in folders:
                folders[folder] = gui.add_folder(folder, expand_by_default=folder in ("Perception", "PID planar"))
            info = field_info(sec, name)
            value = getattr(getattr(self._cfg, sec), name)
            rng = _range_text(info)
            with folders[folder]:
                h = gui.add_number(label, value, step=_STEPS.get(name, 0.05 if isinstance(value, float) else 1),
                                   hint=f"{info['doc']}{' [' + info['unit'] + ']' if info.get('unit') else ''}{rng}")
            h.on_update(lambda event, s=sec, n=name: self._on_field(s, n, event))
            self.handles[(sec, name)] = h

        with gui.add_folder("Config"):
            self._save_path = gui.add_text("file", str(save_path), hint="TOML; evperiscope run --config FILE")
            self._save = gui.add_button("Save config")
        self._save.on_click(lambda _e: self.save())

    def _message(self, text: str, ok: bool = True) -> None:
        with self._lock:
            self.messages.append(text)
            if not ok:
                self.refused.append(text)
        self._msg.content = ("" if ok else "**refused:** ") + text

    def uuid_of(self, section: str, name: str) -> str:
        """The viser uuid of a field's input (what a browser sends in GuiUpdateMessage)."""
        return self.handles[(section, name)]._impl.uuid

    def button_uuid(self, which: str) -> str:
        return {"pause": self._pause, "step": self._step, "seek": self._seek, "save": self._save}[which]._impl.uuid

    # ------------------------------------------------------------ callbacks (viser threads)
    def _on_field(self, section: str, name: str, event: Any) -> None:
        if self._reverting:
            return
        handle = self.handles[(section, name)]
        with self._lock:
            old = getattr(getattr(self._cfg, section), name)
            try:
                value = validate_value(section, name, handle.value)
                new_cfg = self._cfg.replace(**{section: {name: value}})
                self._check(new_cfg)
            except EVPeriscopeError as exc:  # ConfigError, CalibrationError
                self._revert(handle, old)
                self._message(f"{exc}; kept {section}.{name} = {old}", ok=False)
                return
            if value == old:
                return
            self._cfg = new_cfg
            # under the lock: concurrent callbacks (viser's thread pool) submit in the order they built
            # their configs, so the last submitted config holds every accepted change
            self._submitted.append(new_cfg)
            self.control.submit_config(new_cfg)
        self._message(f"{section}.{name}: {old} -> {value} (applied before the next window)")
        if self.bridge is not None:
            from .paths import LOG_TUNING

            self.bridge.log_text(None, f"tuning panel request: {section}.{name} {old} -> {value}", "info", LOG_TUNING)

    def _check(self, cfg: Config) -> None:
        """The pipeline's own input checks (kernel sizes, camera vs geometry, ...)."""
        if self.camera is None:
            return
        from ..pipeline import check_inputs  # core; imported lazily

        check_inputs(cfg, self.camera)

    def _revert(self, handle: Any, old: Any) -> None:
        self._reverting = True
        try:
            handle.value = old
        finally:
            self._reverting = False

    def _toggle_pause(self) -> None:
        if self.control.paused:
            self.control.resume()
            self._pause.label = "Pause"
            self._message("resumed")
        else:
            self.control.pause()
            self._pause.label = "Resume"
            self._message("paused")

    def _do_step(self) -> None:
        if not self.control.paused:
            self.control.pause()
            self._pause.label = "Resume"
        self.control.step_once()
        self._message("single step")

    def _set_speed(self) -> None:
        v = float(self._speed.value)
        if not np.isfinite(v) or v < 0 or v > 1000:
            self._revert(self._speed, float(self.control.speed))
            self._message(f"speed must be between 0 and 1000, got {v}", ok=False)
            return
        self.control.set_speed(v)
        self._message(f"speed {v:g}x" if v > 0 else "speed: as fast as possible")

    def _do_seek(self) -> None:
        s = float(self._seek_s.value)
        if self._t_first_us is None:
            self._message("seek: no window seen yet", ok=False)
            return
        if not np.isfinite(s) or s < 0:
            self._message(f"seek time must be >= 0 s, got {s}", ok=False)
            return
        t_us = int(self._t_first_us + s * 1e6)
        self.control.seek(t_us)
        self._message(f"seek to {s:.3f} s")

    def save(self, path: str | Path | None = None) -> Path:
        """Write the current (tuned) config as TOML that ``evperiscope run --config`` accepts."""
        p = Path(path if path is not None else self._save_path.value).expanduser()
        try:
            with self._lock:
                save_config(self._cfg, p)
        except OSError as exc:
            self._message(f"cannot write {p}: {exc.strerror or exc}", ok=False)
            raise PanelError(f"cannot write {p}: {exc.strerror or exc}") from None
        self._message(f"saved {p}")
        return p

    # ------------------------------------------------------------ observer (run-loop thread)
    @property
    def config(self) -> Config:
        with self._lock:
            return self._cfg

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def on_start(self, info: RunInfo) -> None:
        if info.camera is not None and self.camera is None:
            self.camera = info.camera
        src = info.source
        if src is not None and getattr(src, "t_start_us", None) is not None:
            self._t_first_us = int(src.t_start_us)
            if getattr(src, "t_end_us", None) is not None:
                # from the file's summary (quick_info): exact for a time-sorted stream
                self._seek_s.hint = f"recording length {(src.t_end_us - src.t_start_us) * 1e-6:.2f} s"
        self._status.content = f"run: **{info.name}**" + (
            ", paused before the first window: **Resume** or **Single step**"
            if self._window == 0 and self._t_us is None and self.control.paused else "")

    def on_window(self, frame: Frame) -> None:
        r = frame.result
        if self._t_first_us is None:
            self._t_first_us = int(r.t0_us)
        self._t_us, self._window, self._track = int(r.t1_us), int(r.index), str(r.track_state)
        now = time.monotonic()
        if now - self._last_image_wall < self.image_period_s and not self.control.paused:
            return
        self._last_image_wall = now
        rel = (self._t_us - self._t_first_us) * 1e-6
        state = " (paused)" if self.control.paused else ""
        self._status.content = (f"t = {rel:.3f} s, window {self._window}, track **{self._track}**, "
                                f"{r.n_events} events{state}")
        decay, mask = decay_u8(r), r.mask
        if decay is not None:
            img = decay_rgb(decay, self.image_width)
            self._img_decay.image = img
            self._scene_decay.image = img
        if mask is not None:
            img = mask_rgb(mask, self.image_width)
            self._img_mask.image = img
            self._scene_mask.image = img

    def on_config(self, t_us: int, config: Any, changed: dict[str, Any]) -> None:
        """A config took effect. One this panel submitted: nothing to do (the panel is
        already ahead of it). Any other (another tool, a re-slice): show its values."""
        if config is None:
            return
        with self._lock:
            for i, c in enumerate(self._submitted):
                if c is config:
                    del self._submitted[:i + 1]
                    return
            self._cfg = config
            self._submitted.clear()
            self._reverting = True
            try:
                for (sec, name), h in self.handles.items():
                    v = getattr(getattr(config, sec), name)
                    if h.value != v:
                        h.value = v
            finally:
                self._reverting = False

    def close(self) -> None:
        self._finished = True
        try:
            self._status.content = "run finished: save the config or close the page"
        except Exception:  # noqa: BLE001 - server already stopped
            pass
        if self.stop_on_close:
            self.stop()

    def stop(self) -> None:
        """Stop the viser server (idempotent)."""
        srv, self.server = getattr(self, "server", None), None
        if srv is not None:
            srv.stop()


def _range_text(info: dict) -> str:
    lo, hi = info.get("min"), info.get("max")
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f"; >= {lo:g}"
    if lo is None:
        return f"; <= {hi:g}"
    return f"; range {lo:g} .. {hi:g}"
