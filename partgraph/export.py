"""Export a hierarchy's geometry for viewing: box meshes (and points) coloured by
semantic label as OBJ / PLY / GLB, and headless PNG previews.

Leaf parts are drawn (internal boxes would hide them). Colours come from the
category's colour file (``partgraph.io.semantics.label_colors``), else a colour
hashed from the label path. Coordinates are the shape's own (PartNet: +y up).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import trimesh

from partgraph.hierarchy import Box, Part, Shape
from partgraph.io.atomic import write_bytes_atomic
from partgraph.io.semantics import hashed_color, label_colors

MESH_SUFFIXES = (".obj", ".ply", ".glb")

# Corner index bits (x, y, z) as in Box.corners(); each face as two triangles, outward.
_BOX_TRIANGLES = np.array(
    [
        [0, 2, 1], [1, 2, 3],  # -z
        [4, 5, 6], [5, 7, 6],  # +z
        [0, 1, 4], [1, 5, 4],  # -y
        [2, 6, 3], [3, 6, 7],  # +y
        [0, 4, 2], [2, 4, 6],  # -x
        [1, 3, 5], [3, 7, 5],  # +x
    ]
)  # fmt: skip


def _color(colors: dict[str, tuple[int, int, int]], part: Part) -> tuple[int, int, int]:
    return colors.get(part.full_label) or hashed_color(part.full_label)


def _drawn_parts(shape: Shape) -> list[Part]:
    return [p for p in shape.leaves() if p.box is not None or p.points is not None]


def box_triangles(box: Box) -> np.ndarray:
    """(12, 3, 3) triangles of a box's surface, outward-facing."""
    return box.corners()[_BOX_TRIANGLES]


def shape_box_mesh(shape: Shape, colors: dict[str, tuple[int, int, int]] | None = None):
    """One ``trimesh.Trimesh`` of all leaf boxes, face colours by full label."""
    colors = label_colors(shape.category) if colors is None else colors
    vertices, faces, face_colors = [], [], []
    for part in shape.leaves():
        if part.box is None:
            continue
        offset = 8 * len(vertices)
        vertices.append(part.box.corners())
        faces.append(_BOX_TRIANGLES + offset)
        face_colors += [(*_color(colors, part), 255)] * len(_BOX_TRIANGLES)
    if not vertices:
        raise ValueError(f"shape {shape.name}: no leaf has a box to export")
    return trimesh.Trimesh(
        np.concatenate(vertices),
        np.concatenate(faces),
        face_colors=np.array(face_colors, dtype=np.uint8),
        process=False,
    )


def shape_point_cloud(shape: Shape, colors: dict[str, tuple[int, int, int]] | None = None):
    """A ``trimesh.PointCloud`` of all leaf points, coloured by full label, or None."""
    colors = label_colors(shape.category) if colors is None else colors
    parts = [p for p in shape.leaves() if p.points is not None]
    if not parts:
        return None
    points = np.concatenate([np.asarray(p.points, dtype=np.float64) for p in parts])
    rgba = np.concatenate([np.tile([*_color(colors, p), 255], (len(p.points), 1)) for p in parts])
    return trimesh.PointCloud(points, colors=rgba.astype(np.uint8))


def export_shape(shape: Shape, path: str | os.PathLike) -> list[Path]:
    """Write the leaf boxes to ``path`` (.obj, .ply or .glb by suffix); when the parts
    carry points, also ``<stem>_points.ply``. Returns the files written."""
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"unsupported mesh format {path.suffix!r}; use one of {MESH_SUFFIXES}")
    written = []
    if any(p.box is not None for p in shape.leaves()):
        mesh = shape_box_mesh(shape)
        data = mesh.export(file_type=path.suffix.lower()[1:])
        written.append(write_bytes_atomic(path, data if isinstance(data, bytes) else data.encode()))
    cloud = shape_point_cloud(shape)
    if cloud is not None:
        points_path = path.with_name(f"{path.stem}_points.ply")
        written.append(write_bytes_atomic(points_path, cloud.export(file_type="ply")))
    if not written:
        raise ValueError(f"shape {shape.name}: no leaf has a box or points to export")
    return written


# ---------------------------------------------------------------------------
# PNG previews (matplotlib, Agg backend: no display needed)

VIEWS = {"front": (10, -90), "side": (10, 0), "iso": (25, -60), "top": (85, -90)}
"""Camera (elevation, azimuth) in degrees, in plot coordinates (x, -z, y) so +y is up."""


def _to_plot(xyz: np.ndarray) -> np.ndarray:
    return np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)


def _extent(shape: Shape) -> float:
    """Half-width of the cube that holds every drawn box corner and point."""
    coords = [np.abs(p.box.corners()).max() for p in _drawn_parts(shape) if p.box is not None]
    coords += [np.abs(p.points).max() for p in _drawn_parts(shape) if p.points is not None]
    return float(max(coords, default=1.0)) or 1.0


HIGHLIGHT_EDGE = (0.9, 0.05, 0.05, 1.0)
"""Edge colour of highlighted boxes in previews (red)."""


def _draw_shape(
    ax, shape: Shape, colors, view: str, highlight: frozenset[int] = frozenset()
) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    for part in _drawn_parts(shape):
        rgb = np.array(_color(colors, part)) / 255.0
        if part.box is not None:
            quads = _to_plot(part.box.corners())[
                [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
            ]
            marked = part.id in highlight
            edge, width = (HIGHLIGHT_EDGE, 1.6) if marked else ((*rgb * 0.6, 1.0), 0.4)
            ax.add_collection3d(
                Poly3DCollection(quads, facecolor=(*rgb, 0.55), edgecolor=edge, lw=width)
            )
        if part.points is not None:
            pts = _to_plot(np.asarray(part.points))
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.3, color=rgb, depthshade=False)
    half = 0.8 * _extent(shape)  # the 3D axes' default margins leave room to spare
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_zlim(-half, half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(*VIEWS[view])
    ax.set_axis_off()


def _legend_entries(shapes: list[Shape]) -> dict[str, tuple[int, int, int]]:
    """Colour of every drawn label (path without the root), sorted by label."""
    entries: dict[str, tuple[int, int, int]] = {}
    for shape in shapes:
        colors = label_colors(shape.category)
        for part in _drawn_parts(shape):
            entries.setdefault(part.full_label.split("/", 1)[-1], _color(colors, part))
    return dict(sorted(entries.items()))


def render_preview(
    shapes: list[Shape],
    path: str | os.PathLike,
    titles: list[str] | None = None,
    views: tuple[str, ...] | None = None,
    columns: int | None = None,
    images: list[tuple[str, np.ndarray]] | None = None,
    highlight: list[frozenset[int]] | None = None,
) -> Path:
    """Write a PNG: one shape in several ``views`` (default front, side, iso), or a grid
    of many shapes (default one iso view each), with a legend of the labels shown.
    ``images``: (title, greyscale (H, W) uint8) panels drawn first (an input image);
    ``highlight``: per shape, the ids of leaves whose boxes get a red outline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    if not shapes:
        raise ValueError("nothing to render")
    views = views or (("front", "side", "iso") if len(shapes) == 1 else ("iso",))
    images = images or []
    panels = [(s, i, v) for i, s in enumerate(shapes) for v in views]
    columns = columns or (len(views) if len(shapes) == 1 else min(4, len(panels)))
    rows = -(-(len(images) + len(panels)) // columns)
    legend = _legend_entries(shapes)
    # 6-pt legend text is about 0.045 in a character; keep the panels clear of it.
    legend_width = 0.3 + 0.045 * max((len(label) for label in legend), default=0)
    width = 2.6 * columns + legend_width
    fig = plt.figure(figsize=(width, 2.6 * rows), dpi=100)
    for k, (title, image) in enumerate(images):
        ax = fig.add_subplot(rows, columns, k + 1)
        ax.imshow(image, cmap="gray", vmin=0, vmax=255)
        ax.set_title(title, fontsize=8)
        ax.set_axis_off()
    for k, (shape, index, view) in enumerate(panels, start=len(images)):
        ax = fig.add_subplot(rows, columns, k + 1, projection="3d")
        marked = highlight[index] if highlight else frozenset()
        _draw_shape(ax, shape, label_colors(shape.category), view, marked)
        title = titles[index] if titles else shape.name
        ax.set_title(f"{title} ({view})" if len(views) > 1 else title, fontsize=8)
    handles = [Patch(color=np.array(rgb) / 255.0, label=label) for label, rgb in legend.items()]
    fig.legend(handles=handles, loc="center right", fontsize=6, frameon=False)
    fig.subplots_adjust(left=0.01, right=1 - legend_width / width, wspace=0.02, hspace=0.1)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    return write_bytes_atomic(path, buffer.getvalue())
