"""Point-cloud part geometry for the hierarchical VAE (StructureNet, section 5).

* :mod:`~partgraph_model.pointcloud.part_ae`: the part autoencoder (PointNet encoder of the
  normalised cloud + centre/scale, MLP decoder);
* :mod:`~partgraph_model.pointcloud.pretrain`: ``partgraph pretrain-parts``'s training
  loop, checkpoints and loading;
* :mod:`~partgraph_model.pointcloud.toy`: small procedural datasets for tests and benches.
"""
