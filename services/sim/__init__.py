"""The simulator's pure core: scenes, the rendered camera band, the laser, the robot, a world to step.

Everything here is numpy (and PyYAML for scene files) with no bus and no
clock of its own, so the fast in-process evaluation and the real-time
service drive the same code:

* :mod:`services.sim.scene`: scene files (YAML/JSON) → a validated :class:`~services.sim.scene.Scene`;
* :mod:`services.sim.geometry`: polygons, oriented boxes, rays, circles;
* :mod:`services.sim.render`: the equirectangular band and its ground truth;
* :mod:`services.sim.lidar`: the Fetch's TIM571-like scan;
* :mod:`services.sim.robot`: differential / omnidirectional base with acceleration limits and collisions;
* :mod:`services.sim.world`: one run: robot state, sensors, path length, collision.

Conventions and numbers: docs/sim.md.
"""
