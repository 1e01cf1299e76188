"""Camera service: the robot's 360° camera to the ``frames/equirect`` band.

Modules: ``service`` (settings, the bus side), ``sources`` (device, files,
synthetic; the grabber thread), ``stitch`` (precomputed remaps: dual fisheye
or equirectangular to the band), ``calibration`` (the lens model and its
file), ``align`` and ``calibrate`` (fitting the overlap alignment).
"""
