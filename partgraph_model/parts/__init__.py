"""Part geometry: how the model represents one part, the one plug-in point of the VAE.

* ``box`` (:mod:`.box`): an oriented box, 10 numbers (centre, size, quaternion);
* ``pc`` (:mod:`.cloud`, :mod:`.cloud_model`, :mod:`.cloud_data`): a point cloud,
  encoded by a frozen pre-trained part encoder (``partgraph pretrain-parts``).

Every kind is a :class:`~.registry.PartGeometry` in :data:`~.registry.GEOMETRIES`; it owns
its model class, its training options, its dataset preparation, what it stores in a
checkpoint, how decoded shapes are written and which metrics score them. Training,
checkpoints, sampling, interpolation and evaluation ask the registry
(:func:`~.registry.geometry_named`, :func:`~.registry.geometry_of`) and never branch on
the kind themselves.
"""
