"""Relations between sibling parts: reflective, rotational, translational symmetry; adjacency."""
