"""The ``partgraph`` group starts without importing heavy libraries: commands are
imported lazily, and the group's listing comes from the short help stored in
cli/main.py. Each check runs the CLI in a fresh interpreter and counts what got
imported (no timing: the machine is shared)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import click
import pytest
from fixture_files import linked_root

from cli.main import COMMANDS, LazyGroup, cli, load_command
from partgraph import __version__

REPO = Path(__file__).resolve().parents[1]
FIXTURE_SHAPE = REPO / "fixtures" / "partnet" / "data_v0" / "910000"
PIPELINE = [
    "make-fixtures",
    "build-dataset",
    "detect-relations",
    "export",
    "pretrain-parts",
    "train",
    "sample",
    "reconstruct",
    "eval",
    "interpolate",
    "train-abstraction",
    "abstract",
    "eval-abstraction",
    "edit",
]
HEAVY = ("numpy", "scipy", "trimesh", "open3d", "torch")

_PROBE = """
import contextlib, io, json, sys
from cli.main import cli
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        code = cli(json.loads(sys.argv[1]), standalone_mode=False, prog_name="partgraph")
    except SystemExit as exc:
        code = exc.code
print(json.dumps({"code": code or 0, "output": out.getvalue(), "modules": sorted(sys.modules)}))
"""


def _run_cli(args: list[str]) -> dict:
    """Run the group in a fresh interpreter: exit code, captured output, sys.modules."""
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(args)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def _imported(modules: list[str], names: tuple[str, ...]) -> list[str]:
    """Which of the top-level packages ``names`` appear in ``modules``."""
    tops = {m.partition(".")[0] for m in modules}
    return [name for name in names if name in tops]


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["-h"]])
def test_group_help_and_version_import_nothing_heavy(args):
    result = _run_cli(args)
    assert result["code"] == 0
    assert _imported(result["modules"], HEAVY) == []
    assert not [m for m in result["modules"] if m.startswith("cli.") and m != "cli.main"]


def test_group_help_lists_every_command_in_pipeline_order():
    output = _run_cli(["--help"])["output"]
    listed = output.split("Commands:\n", 1)[1].split()
    assert [word for word in listed if word in COMMANDS] == PIPELINE
    assert "Sibling adjacency and symmetry edges of one shape." in output


def test_version():
    assert _run_cli(["--version"])["output"].strip() == f"partgraph, version {__version__}"


@pytest.mark.parametrize(
    "command", ["build-dataset", "detect-relations", "export", "make-fixtures"]
)
def test_data_command_help_does_not_import_torch(command):
    result = _run_cli([command, "--help"])
    assert result["code"] == 0
    assert f"Usage: partgraph {command}" in result["output"]
    assert _imported(result["modules"], ("torch",)) == []


@pytest.mark.parametrize("module", ["cli.relations", "cli.export", "cli.fixtures"])
def test_data_command_modules_do_not_import_torch(module):
    code = f"import json, sys, {module}; print(json.dumps(sorted(sys.modules)))"
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert _imported(json.loads(done.stdout.splitlines()[-1]), ("torch",)) == []


def test_detect_relations_run_does_not_import_torch():
    result = _run_cli(["detect-relations", str(FIXTURE_SHAPE)])
    assert result["code"] == 0
    assert "TRANS_SYM" in result["output"]
    assert _imported(result["modules"], ("torch",)) == []


def test_build_dataset_run_and_its_workers_do_not_import_torch(tmp_path):
    """In-process (one worker, no time limit) the CLI's own modules show; the worker
    processes import what the pool preloads and what process_shape needs: Open3D,
    but not its drawing package's dash and plotly."""
    root = tmp_path / "root" / "data_v0"
    root.mkdir(parents=True)
    (root / FIXTURE_SHAPE.name).symlink_to(FIXTURE_SHAPE)
    args = ["build-dataset", str(root.parent), "--out", str(tmp_path / "out"), "-q"]
    result = _run_cli([*args, "--workers", "1", "--shape-timeout", "0"])
    assert result["code"] == 0, result["output"]
    assert _imported(result["modules"], ("torch",)) == []
    code = (
        "import importlib, json, sys; from partgraph.dataset.pool import PRELOAD;"
        " [importlib.import_module(m) for m in PRELOAD + ['partgraph.dataset.build']];"
        " print(json.dumps(sorted(sys.modules)))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300
    )
    assert done.returncode == 0, done.stderr
    workers = json.loads(done.stdout.splitlines()[-1])
    assert _imported(workers, ("torch", "dash", "plotly")) == []
    assert _imported(workers, ("open3d",)) == ["open3d"]


def test_a_pooled_build_leaves_the_pipeline_to_its_workers(tmp_path):
    """With worker processes the CLI's own process only scans, schedules and writes the
    dataset-wide files: it imports neither scipy nor Open3D (the forkserver does, while
    the parent scans)."""
    root = linked_root(tmp_path, ("910000", "910001"))
    out = tmp_path / "out"
    result = _run_cli(["build-dataset", str(root), "--out", str(out), "-q", "--workers", "2"])
    assert result["code"] == 0, result["output"]
    assert _imported(result["modules"], ("scipy", "open3d", "torch")) == []
    assert len(list(out.glob("chair_hier/*.json"))) == 2


# ---------------------------------------------------------------------------
# The lazy table against the real commands


def test_lazy_table_is_the_pipeline():
    assert list(COMMANDS) == PIPELINE
    assert cli.list_commands(click.Context(cli)) == PIPELINE


@pytest.mark.parametrize("name", PIPELINE)
def test_stored_short_help_matches_the_command(name):
    command = load_command(COMMANDS[name].target)
    assert command.name == name
    assert COMMANDS[name].short_help == command.get_short_help_str(limit=10_000)


@pytest.mark.parametrize("width", [80, 60, 40])
def test_listing_equals_clicks_own(width):
    """The listing written from the stored short help is the one click writes after
    importing every command, at any terminal width."""
    lazy = LazyGroup("partgraph", lazy=COMMANDS)
    ctx = click.Context(lazy, info_name="partgraph", terminal_width=width)
    stored = ctx.make_formatter()
    lazy.format_commands(ctx, stored)
    assert not lazy.commands  # nothing imported
    imported = ctx.make_formatter()
    click.Group.format_commands(lazy, ctx, imported)
    assert set(lazy.commands) == set(PIPELINE)
    assert stored.getvalue() == imported.getvalue()


def test_get_command_loads_once_and_unknown_is_none():
    group = LazyGroup("partgraph", lazy=COMMANDS)
    ctx = click.Context(group)
    first = group.get_command(ctx, "export")
    assert first is group.get_command(ctx, "export")
    assert list(group.commands) == ["export"]
    assert group.get_command(ctx, "no-such-command") is None


def test_unknown_command_is_a_usage_error():
    from click.testing import CliRunner

    result = CliRunner().invoke(cli, ["no-such-command"])
    assert result.exit_code == 2 and "No such command" in result.output


@pytest.mark.parametrize("module", ["partgraph", "cli.main"])
def test_python_dash_m(module):
    done = subprocess.run(
        [sys.executable, "-m", module, "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("Usage: partgraph ")
