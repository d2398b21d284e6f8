"""Independent readers of generated PartNet-format fixture folders, shared by the
fixture tests (not the generator's own code, so the tests check what it wrote)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from partgraph.fixtures import primitives as P
from partgraph.geometry.mesh import clean_mesh
from partgraph.hierarchy import PartMesh

BUNDLED = Path(__file__).resolve().parents[1] / "fixtures" / "partnet" / "data_v0"
"""The bundled fixture shape folders."""


def linked_root(base: Path, shapes: Sequence[str]) -> Path:
    """A PartNet root ``base/root`` whose ``data_v0`` links the named bundled shapes."""
    data = base / "root" / "data_v0"
    data.mkdir(parents=True)
    for anno_id in shapes:
        (data / anno_id).symlink_to(BUNDLED / anno_id)
    return data.parent


def build_fixtures(shapes: Sequence[str], build: Callable[[Path, Path], object]):
    """Two pytest fixtures over the named bundled shapes: ``built``, (root, out) of one
    ``build(root, out)`` a module, and ``folder``, (root, a copy of that out) for a
    test that changes the dataset folder. Assign both in the test module."""

    @pytest.fixture(scope="module")
    def built(tmp_path_factory):
        base = tmp_path_factory.mktemp("build")
        root = linked_root(base, shapes)
        build(root, base / "reference")
        return root, base / "reference"

    @pytest.fixture
    def folder(built, tmp_path):
        root, reference = built
        out = tmp_path / "out"
        shutil.copytree(reference, out, symlinks=True)
        return root, out

    return built, folder


def read_obj(path: Path) -> PartMesh:
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(x) - 1 for x in line.split()[1:4]])
    return PartMesh(np.array(verts).reshape(-1, 3), np.array(faces, dtype=np.int64).reshape(-1, 3))


def nodes_of(folder: Path) -> list[dict]:
    """The nodes of ``result_after_merging.json`` in preorder."""
    tree = json.loads((folder / "result_after_merging.json").read_text())
    out, stack = [], [tree[0]]
    while stack:
        n = stack.pop()
        out.append(n)
        stack += reversed(n.get("children", []))
    return out


def node_mesh(folder: Path, node: dict) -> PartMesh:
    meshes = [read_obj(folder / "objs" / f"{o}.obj") for o in node["objs"]]
    return clean_mesh(PartMesh.concatenate(meshes))


def tree_files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def edge_matrix(rel: dict) -> np.ndarray:
    """The 4 x 4 transform of a ground-truth symmetry edge, rebuilt from its params."""
    p = rel["params"]
    if rel["type"] == "REF_SYM":
        return P.reflection(p[3:6], p[0:3])
    if rel["type"] == "TRANS_SYM":
        return P.translation(p)
    return P.rotation(p[3:6], p[6], p[0:3])
