"""``partgraph eval`` and ``partgraph interpolate``: metrics and latent interpolation of a
trained box VAE run."""

from __future__ import annotations

from pathlib import Path

import click

from partgraph.io.structurenet import read_shape_json


class _Bars:
    """One tqdm bar per stage of an evaluation, opened when the stage starts."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bars: dict = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if stage not in self.bars:
            # disable=None: no bar when stderr is not a terminal (logs, CI)
            self.bars[stage] = tqdm(total=total, desc=stage, unit="", leave=False, disable=None)
        self.bars[stage].update(done)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


@click.command("eval")
@click.argument("run", type=click.Path(exists=True))
@click.option("--split", default="test", show_default=True, help="Split list to evaluate.")
@click.option(
    "--generate", default=0, show_default=True,
    help="Also decode this many z ~ N(0, I) and compute the generation metrics.",
)  # fmt: skip
@click.option("--dataset", type=click.Path(exists=True, file_okay=False), default=None,
              help="Dataset root (default: the one RUN was trained on).")  # fmt: skip
@click.option("--all-shapes", is_flag=True, help="Full split list, not the clean subset.")
@click.option(
    "--points", default=2048, show_default=True,
    help="Points sampled on every shape for the generation metrics.",
)  # fmt: skip
@click.option("--seed", default=0, show_default=True, help="Latent and point-sampling seed.")
@click.option("--batch-size", default=32, show_default=True)
@click.option("--limit", type=int, default=None, help="Only the first N shapes of the split.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda...")
@click.option(
    "--backend", type=click.Choice(["auto", "gemm", "kdtree"]), default="auto",
    show_default=True, help="Chamfer matrices: auto = GEMM blocks; kdtree = exact scipy KD-tree.",
)  # fmt: skip
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="metrics.json path (default: RUN/metrics.json).")  # fmt: skip
@click.option("--no-progress", is_flag=True)
def eval_command(run, split, generate, dataset, all_shapes, points, seed, batch_size, limit,
                 device, backend, out, no_progress) -> None:  # fmt: skip
    """Reconstruction errors (E_P, E_H, E_R, E_rc, E_gc) of RUN on a split, and with
    --generate the generation metrics (quality, coverage, MMD-CD, COV, 1-NNA); prints a
    table with the protocol and writes metrics.json."""
    from partgraph_model.applications.evaluate import EvalSettings, evaluate_run, format_table

    settings = EvalSettings(split=split, generate=generate, points=points, seed=seed,
                            batch_size=batch_size, device=device, backend=backend,
                            limit=limit)  # fmt: skip
    bars = _Bars(not no_progress)
    try:
        result, path = evaluate_run(
            run, settings, dataset, False if all_shapes else None, out, progress=bars
        )
    finally:
        bars.close()
    click.echo(format_table(result))
    click.echo(f"wrote {path}")


@click.command("interpolate")
@click.argument("run", type=click.Path(exists=True))
@click.argument("shape_a", type=click.Path(exists=True, dir_okay=False))
@click.argument("shape_b", type=click.Path(exists=True, dir_okay=False))
@click.option("--steps", default=8, show_default=True, help="Decoded steps, endpoints included.")
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--part", default=None,
              help="Interpolate only this part's subtree (label, e.g. chair_back).")  # fmt: skip
@click.option(
    "--format", "mesh_format", type=click.Choice(["obj", "ply", "glb"]), default="obj",
    show_default=True,
)  # fmt: skip
@click.option("--device", default="auto", show_default=True)
def interpolate_command(run, shape_a, shape_b, steps, out, part, mesh_format, device) -> None:
    """Decode STEPS codes on the line between SHAPE_A's and SHAPE_B's codes (or, with
    --part, between their part subtrees' features inside SHAPE_A): step_XX.json, box
    meshes and interpolation.png in OUT."""
    from partgraph_model.applications.interpolate import interpolate
    from partgraph_model.data import DatasetError, check_shape
    from partgraph_model.parts.registry import geometry_of
    from partgraph_model.runs.checkpoint import load_run_model
    from partgraph_model.runs.device import resolve_device

    model = load_run_model(run, resolve_device(device))
    paths = [Path(shape_a), Path(shape_b)]
    shapes = [read_shape_json(path, category=model.config.category) for path in paths]
    shapes = geometry_of(model).with_dataset_geometry(model, shapes, paths)
    for shape, path in zip(shapes, paths, strict=True):
        try:
            check_shape(shape, model.semantics, model.config.max_children)
        except DatasetError as exc:
            raise DatasetError(f"cannot encode {path}: {exc}") from None
    result = interpolate(model, shapes[0], shapes[1], out, steps, part, mesh_format)
    sizes = ", ".join(str(len(s.parts())) for s in result.shapes)
    click.echo(f"wrote {len(result.shapes)} steps (parts: {sizes}) to {out}")
