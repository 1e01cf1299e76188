"""Base bridge service: relays ``cmd/velocity`` to the robot's base through a
zenoh ROS bridge, under the safety gate of :mod:`services.base.safety`, and
the robot's laser and odometry back to the bus (see :mod:`services.base.service`)."""
