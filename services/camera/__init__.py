"""Camera service: the robot's 360° camera to the ``frames/equirect`` band."""
