"""`dvm synth`: the data engine."""

from __future__ import annotations

from pathlib import Path

import click

from dvmcli.cli.app import _console, _progress, cli


@cli.command()
@click.argument("out_dir", type=click.Path(path_type=Path, file_okay=False))
@click.option("--split", type=click.Choice(["train", "test"]), default="train", show_default=True,
              help="Object split; train and test never share an object.")  # fmt: skip
@click.option("--objects", type=click.IntRange(1), default=50, show_default=True, help="Objects to render.")
@click.option("--views", type=click.IntRange(2), default=8, show_default=True, help="Orbit views per object.")
@click.option("--pairs-per-object", type=click.IntRange(1), default=8, show_default=True)
@click.option("--max-angle", type=click.FloatRange(0, 180, min_open=True), default=None,
              help="Pairs only of views at most this many degrees apart (default: any).")  # fmt: skip
@click.option("--size", type=click.IntRange(32, 1024), default=128, show_default=True, help="Image side, px.")
@click.option(
    "--scenes", type=click.IntRange(0), default=0, show_default=True, help="Cluttered detector scenes."
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes.")
@click.option("--textured-share", type=click.FloatRange(0, 1), default=0.85, show_default=True,
              help="Share of objects without a texture of their own that get an image texture "
                   "(0: plain colours, the weakly textured case).")  # fmt: skip
@click.option("--scene-style", type=click.Choice(["studio", "tabletop"]), default="studio",
              show_default=True,
              help="studio: square scenes of 2-4 objects on a flat background, twice --size; "
                   "tabletop: photo-like 640x480 tables of 5-15 objects with shadows, occlusion "
                   "and a camera model.")  # fmt: skip
def synth(
    out_dir,
    split,
    objects,
    views,
    pairs_per_object,
    max_angle,
    size,
    scenes,
    seed,
    workers,
    textured_share,
    scene_style,
) -> None:
    """Render object-centred views and cluttered scenes with exact ground truth."""
    from dvmcli.synth.dataset import SynthConfig, synthesise

    cfg = SynthConfig(split=split, objects=objects, views=views, pairs_per_object=pairs_per_object,
                      max_angle_deg=max_angle,
                      size=size, scenes=scenes, seed=seed, workers=workers,
                      textured_share=textured_share, scene_style=scene_style)  # fmt: skip
    with _progress() as progress:
        task = progress.add_task(f"rendering {split}", total=None)

        def tick(n: int, total: int) -> None:
            progress.update(task, completed=n, total=total)

        meta = synthesise(out_dir, cfg, tick)
    _console().print(
        f"{meta['views']} views of {len(meta['objects'])} objects, {meta['pairs']} pairs, "
        f"{meta['scenes']} scenes in {meta['wall_s']:.1f} s ({meta['images_per_s']} images/s) -> {out_dir}"
    )
