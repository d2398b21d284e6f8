"""Structure-preserving editing of box shapes and point clouds (``partgraph edit``)."""
