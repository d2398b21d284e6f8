"""Tensor kernels shared by the models, losses and metrics (plain functions over tensors).

* :mod:`~partgraph_model.ops.nearest`: squared distances, nearest neighbours and chamfer
  distances between point sets.
"""
