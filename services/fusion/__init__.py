"""Fusion service: the 10 Hz reflex loop from scores to ``cmd/velocity``."""
