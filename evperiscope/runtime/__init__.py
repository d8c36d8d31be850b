"""The run loop and its configurations.

- :mod:`.loop`: :class:`RunLoop`, the one loop (source -> windows -> Pipeline -> controller -> link ->
  observers), with pacing and the :class:`RunControl` hand-over between windows;
- :mod:`.sources`: recording, open-loop simulator and ready windows as loop sources;
- :mod:`.runner`: :class:`Runner`, a recording or live stream (``evperiscope run``);
- :mod:`.closed_loop`: :func:`fly`, simulator + mission + vehicle link (``evperiscope fly``);
- :mod:`.exporters`: the TUM trajectory and centroid CSV observers of ``evperiscope run``;
- :mod:`.warmup`: :func:`warm_up`, the compiled kernels loaded before a real-time run;
- :mod:`.remote`: :class:`RunControl`, the thread-safe remote of a run;
- :mod:`.truth`: ground truth beside a recording.
"""

from .loop import RunLoop, Tick
from .remote import RunControl
from .runner import Runner, RunStats
from .sources import RecordingSource, SimulatorSource, WindowSource
from .truth import GT_TOPIC, gt_sidecar, read_ground_truth, truth_lookup
from .warmup import WARM_UP_WINDOWS, warm_up


def __getattr__(name: str):
    if name == "fly":  # simulator and control loaded only when a flight is asked for
        from .closed_loop import fly

        return fly
    raise AttributeError(name)


__all__ = ["GT_TOPIC", "WARM_UP_WINDOWS", "RecordingSource", "RunControl", "RunLoop", "RunStats", "Runner",
           "SimulatorSource", "Tick", "WindowSource", "fly", "gt_sidecar", "read_ground_truth", "truth_lookup",
           "warm_up"]
