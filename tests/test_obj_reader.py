"""The OBJ reader: its bulk path gives exactly what the line-by-line reader gives, and
anything unusual still reads (or fails) line by line."""

import numpy as np
import pytest

from partgraph.io.obj import ObjParseError, _block_parse, _parse_lines, parse_obj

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


BLOCK_CASES = {
    "header": "# made by a tool\n\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "no final newline": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3",
    "crlf blocks": "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n",
    "exponents": "v -1e-3 2.5E+2 0\nv 1 0 0\nv 0 1 0\nf 3 2 1\n",
    "comment in block": "v 0 0 0\n# moved\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "normals": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1 2 3\n",
    "blank line at end": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n\n",
}


@pytest.mark.parametrize("name", sorted(BLOCK_CASES))
def test_whole_block_reading_gives_what_the_line_reader_gives(name):
    text = BLOCK_CASES[name]
    lines = _parse_lines(text.splitlines(), "part.obj")
    mesh = parse_obj(text)
    assert np.array_equal(mesh.vertices, lines.vertices)
    assert np.array_equal(mesh.faces, lines.faces)
    # The block reader takes the plain layouts and leaves every other one alone.
    plain = name in ("header", "no final newline", "crlf blocks", "exponents")
    assert (_block_parse(text) is not None) == plain


@pytest.mark.parametrize("text", ["v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", CASES["quad"]])
def test_whole_block_reading_refuses_what_it_cannot_check(text):
    assert _block_parse(text) is None
