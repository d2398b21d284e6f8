"""Relations between sibling parts: symmetry (reflective, rotational, translational) and adjacency.

Public API: :class:`RelationConfig`, :func:`detect_sibling_relations` (one parent's
children), :func:`annotate_relations` (every parent of a shape) and
:func:`read_mesh_parts` (a mesh file's objects or components as a flat shape).
"""

from partgraph.relations.detect import (
    RelationConfig,
    RelationError,
    annotate_relations,
    detect_sibling_relations,
)
from partgraph.relations.meshfile import MeshFileError, read_mesh_parts

__all__ = [
    "MeshFileError",
    "RelationConfig",
    "RelationError",
    "annotate_relations",
    "detect_sibling_relations",
    "read_mesh_parts",
]
