"""Tensor operations the model shares, one topic a module (rotations, ...)."""
