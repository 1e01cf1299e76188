"""Detic scorer service: scores every sector of the band against the instruction."""
