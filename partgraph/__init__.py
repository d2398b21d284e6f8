"""partgraph: PartNet-style part hierarchies to StructureNet-format datasets.

Stages, in the order data flows: ``io`` (read PartNet, read/write StructureNet),
``geometry`` (boxes, samples, distances), ``relations`` (symmetry, adjacency),
``hierarchy`` (the data model), ``dataset`` (the build pipeline).
"""

__version__ = "0.1.0"
