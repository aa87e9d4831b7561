"""`dvm train` (the rotation network) and `dvm train-detector` (the lite detector)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from dvmcli.cli.app import _console, _progress, cli
from dvmcli.errors import InputError


@cli.command()
@click.option("--config", "config_file", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="JSON file of TrainConfig fields (flags override it).")  # fmt: skip
@click.option("--data", multiple=True, type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Synth folder(s) of the train split.")  # fmt: skip
@click.option("--val-data", multiple=True, type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Synth folder(s) of the test split for held-out curves.")  # fmt: skip
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Run folder (resumes from its last.pt).")  # fmt: skip
@click.option("--model", default=None, help="Model config name (lite, croco-b).")
@click.option("--set", "overrides", multiple=True, help="Model config override, e.g. --set head=regression.")
@click.option("--init", default=None, help="Weights to start from.")
@click.option("--grow", is_flag=True, default=None,
              help="--init may be a shallower model: the blocks it lacks start as identities.")  # fmt: skip
@click.option("--steps", type=click.IntRange(1), default=None)
@click.option("--batch", type=click.IntRange(1), default=None)
@click.option("--lr", type=float, default=None)
@click.option("--seed", type=int, default=None)
@click.option("--threads", type=click.IntRange(0), default=None)
@click.option("--time-limit", "time_limit_s", type=float, default=None, help="Stop and save after seconds.")
@click.option("--corr-weight", type=float, default=None, help="Weight of the voxel-correspondence loss.")
@click.option("--corr-kind", type=click.Choice(["ce", "l2"]), default=None,
              help="Its form: cross-entropy of the assignment (ce) or expected-position L2.")  # fmt: skip
@click.option("--surface-weight", type=float, default=None,
              help="Weight of matching co-visible mesh surface points (3-D supervision).")  # fmt: skip
@click.option("--occupancy-weight", type=float, default=None,
              help="Weight of objectness against the voxels the mesh surface crosses.")  # fmt: skip
@click.option("--token-weight", type=float, default=None,
              help="Weight of 2-D token matching of co-visible surface points.")  # fmt: skip
@click.option("--pretext", is_flag=True, default=None,
              help="First stage: encoder + cross-attention only (token, completion losses).")  # fmt: skip
@click.option("--completion-weight", type=click.FloatRange(0), default=None,
              help="With --pretext: weight of CroCo's masked cross-view completion.")  # fmt: skip
@click.option("--mask-ratio", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=None,
              help="Share of the query's tokens masked for completion (default 0.9).")  # fmt: skip
@click.option("--curriculum", nargs=2, type=(float, int), default=None, metavar="START_DEG STEPS",
              help="Grow the cap on pair rotation from START_DEG to 180 over STEPS.")  # fmt: skip
@click.option("--roll-prob", type=float, default=None, help="Chance of rolling the query crop in-plane.")
@click.option("--temperature-anneal", nargs=2, type=(float, int), default=None, metavar="START STEPS",
              help="Anneal the assignment temperature from START to the model's over STEPS.")  # fmt: skip
def train(config_file, data, val_data, out, model, overrides, init, grow, steps, batch, lr, seed, threads,
          time_limit_s, corr_weight, corr_kind, surface_weight, occupancy_weight, token_weight, pretext,
          completion_weight, mask_ratio, curriculum, roll_prob, temperature_anneal) -> None:  # fmt: skip
    """Train the rotation network on `dvm synth` data (resumable; torchrun for DDP)."""
    import dataclasses

    from dvmcli.rotation.network import CONFIGS, DVMNetConfig
    from dvmcli.train.loop import TrainConfig
    from dvmcli.train.loop import train as run_train

    fields = {}
    if config_file is not None:
        try:
            fields = json.loads(config_file.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{config_file}: not valid JSON: {exc}") from None
        valid = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = set(fields) - valid
        if unknown:
            raise InputError(f"{config_file}: unknown fields {sorted(unknown)}; valid: {sorted(valid)}")
    flags = {"data": tuple(map(str, data)) or None, "val_data": tuple(map(str, val_data)) or None,
             "out": str(out) if out else None, "model": model, "init": init, "grow": grow, "steps": steps,
             "batch": batch, "lr": lr, "seed": seed, "threads": threads, "time_limit_s": time_limit_s,
             "corr_weight": corr_weight, "corr_kind": corr_kind, "roll_prob": roll_prob,
             "surface_weight": surface_weight, "occupancy_weight": occupancy_weight,
             "token_weight": token_weight, "pretext": pretext, "completion_weight": completion_weight,
             "mask_ratio": mask_ratio}  # fmt: skip
    if curriculum is not None:
        flags["curriculum_start_deg"], flags["curriculum_steps"] = curriculum
    if temperature_anneal is not None:
        flags["temperature_start"], flags["temperature_steps"] = temperature_anneal
    fields.update({k: v for k, v in flags.items() if v is not None})
    for key in ("data", "val_data"):
        if key in fields:
            fields[key] = tuple(fields[key])
    mo = dict(fields.get("model_overrides", {}))
    types = {f.name: f.type for f in dataclasses.fields(DVMNetConfig)}
    for item in overrides:
        k, sep, v = item.partition("=")
        if not sep or k not in types:
            raise InputError(f"--set {item!r}: expected FIELD=VALUE with FIELD in {sorted(types)}")
        base = getattr(CONFIGS["lite"], k)
        mo[k] = type(base)(v) if not isinstance(base, bool) else v.lower() in ("1", "true", "yes")
    fields["model_overrides"] = mo
    cfg = TrainConfig(**fields)
    if not cfg.data:
        raise InputError("no training data: give --data DIR (made by `dvm synth --split train`)")
    if cfg.model not in CONFIGS:
        raise InputError(f"unknown model {cfg.model!r}; valid names: {', '.join(sorted(CONFIGS))}")
    if cfg.corr_kind not in ("ce", "l2"):
        raise InputError(f"unknown corr_kind {cfg.corr_kind!r}; valid: ce, l2")
    if cfg.pretext and cfg.token_weight <= 0 and cfg.completion_weight <= 0:
        raise InputError("--pretext trains on token matching or completion: give --token-weight > 0 "
                         "or --completion-weight > 0")  # fmt: skip
    if cfg.completion_weight > 0 and not cfg.pretext:
        raise InputError("--completion-weight is a pretext loss: add --pretext")
    if cfg.completion_weight > 0:
        from dvmcli.train.pretext import masked_count

        try:
            masked_count(
                cfg.mask_ratio, dataclasses.replace(CONFIGS[cfg.model], **cfg.model_overrides).grid ** 2
            )
        except ValueError as exc:
            raise InputError(f"--mask-ratio: {exc}") from None
    if cfg.grow and not cfg.init:
        raise InputError("--grow deepens the model given by --init: give --init WEIGHTS")
    with _progress() as progress:
        task = progress.add_task("training", total=cfg.steps)

        def tick(step: int, total: int, rec: dict) -> None:
            extra = f" val {rec['val']['mean_deg']:.1f} deg" if "val" in rec else ""
            if "token_top1" in rec:
                extra += f" token top-1 {rec['token_top1']:.2f}"
            if "completion" in rec:
                extra += f" completion {rec['completion']:.3f}"
            desc = f"loss {rec['loss']:.3f} {rec['pairs_per_s']:.0f} pairs/s{extra}"
            progress.update(task, completed=step, description=desc)

        summary = run_train(cfg, tick)
    _console().print(f"trained to step {summary['steps']}; weights in {summary['out']}/model.safetensors")


@cli.command(name="train-detector")
@click.argument("scenes", nargs=-1, required=True,
                type=click.Path(path_type=Path, file_okay=False, exists=True))  # fmt: skip
@click.option("-o", "--output", type=click.Path(path_type=Path, dir_okay=False), required=True,
              help="Weights file to write (.safetensors).")  # fmt: skip
@click.option("--steps", type=click.IntRange(0), default=5000, show_default=True,
              help="Head training steps; 0 keeps the head of --init and refits the rankers.")  # fmt: skip
@click.option("--batch", type=click.IntRange(1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(0, min_open=True), default=2e-3, show_default=True)
@click.option("--time-budget", type=click.FloatRange(0, min_open=True), default=None,
              help="Stop the head's training after this many seconds.")  # fmt: skip
@click.option("--rank-pairs", type=click.IntRange(1), default=1500, show_default=True,
              help="Scene pairs whose proposals fit the rankers.")  # fmt: skip
@click.option("--app-steps", type=click.IntRange(0), default=1500, show_default=True,
              help="Appearance-head steps; 0 keeps the one of --init.")  # fmt: skip
@click.option("--app-pairs", type=click.IntRange(1), default=4000, show_default=True,
              help="Scene pairs the appearance head learns from.")  # fmt: skip
@click.option("--target-steps", type=click.IntRange(0), default=3000, show_default=True,
              help="Target-head steps (proposals of the reference's object); 0 keeps --init's.")  # fmt: skip
@click.option("--target-pairs", type=click.IntRange(1), default=8000, show_default=True,
              help="Scene pairs the target head learns from.")  # fmt: skip
@click.option("--rank-hidden", type=click.IntRange(0), default=16, show_default=True,
              help="Hidden units of the listwise rankers; 0: logistic regressions.")  # fmt: skip
@click.option("--refine-steps", type=click.IntRange(0), default=0, show_default=True,
              help="Refinement-head steps (the second stage); 0 keeps --init's, if any.")  # fmt: skip
@click.option("--refine-pairs", type=click.IntRange(1), default=8000, show_default=True,
              help="Scene pairs after the rank pairs that the refinement head learns from.")  # fmt: skip
@click.option("--verify-steps", type=click.IntRange(0), default=0, show_default=True,
              help="Verifier steps (the second stage's identity check); 0 keeps --init's.")  # fmt: skip
@click.option("--verify-pairs", type=click.IntRange(1), default=30000, show_default=True,
              help="Scene pairs after the rank pairs that the verifier learns from.")  # fmt: skip
@click.option("--init", default=None, help="Start from these lite-detector weights (path or bundled name).")
@click.option("--cache", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Cache file of the head's inputs: read if it exists, else written.")  # fmt: skip
@click.option("--working-size", type=click.IntRange(64, 1024), default=320, show_default=True,
              help="Scenes' longer side for the heads, px; run the detector at the same size.")  # fmt: skip
@click.option("--segment-proposals", type=click.IntRange(0), default=0, show_default=True,
              help="Segment boxes in the pools the rankers and the fusion learn on (run the detector "
                   "with as many).")  # fmt: skip
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(0), default=0, show_default=True,
              help="torch threads; 0: default.")  # fmt: skip
def train_detector(scenes, output, steps, batch, lr, time_budget, rank_pairs, app_steps, app_pairs,
                   target_steps, target_pairs, rank_hidden, refine_steps, refine_pairs, verify_steps,
                   verify_pairs, init, cache, working_size, segment_proposals, seed,
                   threads) -> None:  # fmt: skip
    """Train the lite detector (proposal, appearance, target and refinement heads, verifier,
    rankers) on `dvm synth --scenes`."""
    import torch

    from dvmcli.train.detector import train_lite_detector

    if output.suffix != ".safetensors":
        raise InputError(f"--output must be a .safetensors file, got {output}")
    if threads:
        torch.set_num_threads(threads)
    with _progress() as progress:
        tasks: dict[str, int] = {}

        def tick(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = progress.add_task(stage, total=total)
            progress.update(tasks[stage], completed=done)

        try:
            summary = train_lite_detector(list(scenes), output, steps, batch, lr, time_budget, rank_pairs,
                                          seed, init, cache, app_steps, app_pairs, target_steps,
                                          target_pairs, rank_hidden, refine_steps, refine_pairs,
                                          verify_steps=verify_steps, verify_pairs=verify_pairs,
                                          working_size=working_size,
                                          segment_proposals=segment_proposals, progress=tick)  # fmt: skip
        except ValueError as exc:
            raise InputError(str(exc)) from None
    _console().print(json.dumps(summary, indent=1))
    _console().print(f"wrote {output}")
