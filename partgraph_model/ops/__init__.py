"""Tensor kernels shared by the models, losses and metrics (plain functions over tensors,
one topic a module).

* :mod:`~partgraph_model.ops.nearest`: squared distances, nearest neighbours and chamfer
  distances between point sets;
* :mod:`~partgraph_model.ops.rotation`: quaternions, rotation matrices and the box
  symmetry tables (the torch twin of :mod:`partgraph.geometry.rotation`);
* :mod:`~partgraph_model.ops.boxes`: points, distances and relation transforms of
  oriented boxes.
"""
