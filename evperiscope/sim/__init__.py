"""evperiscope.sim: a physically grounded simulator of the EVPeriscope rig.

* :mod:`.simulator` -- :class:`Simulator` (one 5 ms window per ``step``), ``run_to_mcap``
* :mod:`.step`, :mod:`.recording` -- what a step returns; writing a run as a bag, decay images
* :mod:`.scenarios` -- named scenarios (``list_scenarios()``), scripted pilot
* :mod:`.sensor_model`, :mod:`.sensor_kernels` -- DVXplorer-like event sensor (thresholds, refractory, 5 kHz
  readout, noise)
* :mod:`.propellers` -- closed-form blade-edge crossing times per pixel
* :mod:`.scene` -- sky, clouds, sun, UAV silhouette, occluders
* :mod:`.dynamics`, :mod:`.flight_kernel`, :mod:`.wind`, :mod:`.sensors` -- PX4-like flight, wind, VIO/GPS (sim-flight)
* :mod:`.world`, :mod:`.world_sensors` -- trees, grass, depth rendering, UGV sensors (mapping)

Nothing is imported at package import time (numba kernels compile lazily).
"""


def __getattr__(name):
    if name in ("Simulator", "StepOutput", "list_scenarios", "T0_US"):
        from . import simulator

        return getattr(simulator, name)
    if name in ("decay_png", "decay_image"):
        from . import recording

        return getattr(recording, name)
    raise AttributeError(name)
