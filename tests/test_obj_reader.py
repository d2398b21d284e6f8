"""The OBJ reader: its bulk path gives exactly what the line-by-line reader gives, and
anything unusual still reads (or fails) line by line."""

import numpy as np
import pytest

from partgraph.io.obj import ObjParseError, parse_obj

CASES = {
    "plain": "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1.5e-3\nf 1 2 3\nf 1 3 4\n",
    "slashes": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1\n",
    "crlf": "o part\r\nv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nusemtl a\r\nf 1 2 3\r\n",
    "quad": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n",
    "negative": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",
    "interleaved": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv 0 0 1\nf 1 2 4\n",
}
EXPECTED_FACES = {
    "plain": [[0, 1, 2], [0, 2, 3]],
    "slashes": [[0, 1, 2]],
    "crlf": [[0, 1, 2]],
    "quad": [[0, 1, 2], [0, 2, 3]],
    "negative": [[0, 1, 2]],
    "interleaved": [[0, 1, 2], [0, 1, 3]],
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_every_layout_reads_the_same(name):
    mesh = parse_obj(CASES[name])
    assert mesh.faces.tolist() == EXPECTED_FACES[name]
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape[1] == 3
    if name == "plain":
        assert mesh.vertices[3, 2] == 1.5e-3


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", ":4: bad face index 'x'"),
        ("v 0 0 0\nf 1 2 3\nv 1 0 0\nv 0 1 0\n", ":2: face index '2' out of range"),
        ("v 0 0\nf 1 1 1\n", ":1: bad vertex line"),
        ("v 0 0 0\nv 1 0 0\nf 1 2\n", ":3: a face needs 3 vertices"),
    ],
)
def test_bad_files_name_the_line(text, message):
    with pytest.raises(ObjParseError, match=message):
        parse_obj(text, "part.obj")
