"""Geometry of parts: mesh clean-up, minimum-volume boxes, surface samples, distances."""
