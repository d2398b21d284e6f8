"""Relations between sibling parts: symmetry (reflective, rotational, translational) and adjacency."""
