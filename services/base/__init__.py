"""Base bridge service: relays ``cmd/velocity`` to the robot's base."""
