"""Structure-preserving editing (``partgraph edit``), for notebooks and scripts::

    from partgraph_model.edit import PartEdit, EditSettings, edit_shape, edit_report
    result = edit_shape(model, shape, [PartEdit("leg[0]", scale=(1, 1.3, 1))])
    edit_report(model, result)["edits"][0]["chamfer_after"]

The implementation lives in :mod:`partgraph_model.applications.edit`.
"""

from partgraph_model.applications.edit.cloud import CloudEdit, edit_cloud, write_cloud_edit
from partgraph_model.applications.edit.edits import (
    EditError,
    PartEdit,
    parse_rotation,
    parse_vector,
    select_part,
)
from partgraph_model.applications.edit.optimise import (
    EditResult,
    EditSettings,
    EditTarget,
    edit_code,
    edit_shape,
)
from partgraph_model.applications.edit.report import edit_report, write_edit

__all__ = [
    "CloudEdit",
    "EditError",
    "EditResult",
    "EditSettings",
    "EditTarget",
    "PartEdit",
    "edit_cloud",
    "edit_code",
    "edit_report",
    "edit_shape",
    "parse_rotation",
    "parse_vector",
    "select_part",
    "write_cloud_edit",
    "write_edit",
]
