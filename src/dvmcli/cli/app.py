"""The `dvm` group and what its commands share: options, the estimator, errors as one line."""

from __future__ import annotations

import sys

import click

from dvmcli import __version__
from dvmcli.errors import DvmError


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=_console(), transient=False,
    )  # fmt: skip


def _meta_option(*decls: str, help: str, **kw):
    """An option shared by every estimating command, kept in the context (see _store_meta)."""
    return click.option(*decls, default=None, expose_value=False, callback=_store_meta, help=help, **kw)


def estimation_options(f):
    """Options shared by `estimate` and `batch`."""
    opts = [
        click.option(
            "--weights", default=None, help="Weights of a learned rotation backend: path or bundled name."
        ),
        click.option(
            "--detector",
            default=None,
            help="Detector backend: lite (the default without --bbox), foundation, full-image, given.",
        ),
        _meta_option(
            "--ranking",
            type=click.Choice(["both", "prompt", "reference"]),
            help="Lite detector ranking (default both): prompt + objectness, reference features, or both.",
        ),
        _meta_option(
            "--detector-weights", help="Lite detector weights: path or bundled name (default detector-lite)."
        ),
        _meta_option(
            "--second-stage",
            type=click.IntRange(0),
            help="Lite detector: its best proposals that the second stage refines on a zoomed crop, "
            "verifies and re-ranks (default 20, the best 7 first and the rest only where none of them "
            "is sure; 0: off).",
        ),
        _meta_option(
            "--match-check",
            type=click.IntRange(0),
            help="Lite detector: its best candidates re-ranked by keypoint matches to the reference box "
            "and by their outlines' likeness to its outline (default 14; 0: off, faster but finds fewer "
            "objects).",
        ),
        click.option(
            "--detect-ref",
            is_flag=True,
            default=False,
            expose_value=False,
            callback=_store_meta,
            help="Without --ref-bbox, find the object in the reference too (from the prompt).",
        ),
        _meta_option(
            "--proposal-model",
            help="Foundation detector: a local OWLv2 or GroundingDINO folder (transformers).",
        ),
        _meta_option(
            "--ranker-model",
            help="Foundation detector: a local DINOv2 folder or facebookresearch .pth for re-ranking.",
        ),
        click.option(
            "--rotation",
            "rotation",
            default="fused",
            show_default=True,
            help="Rotation backend: fused (matcher, else network), matching, dvmnet.",
        ),
        click.option(
            "--features",
            default=None,
            help="Feature extractor of matching backends (xfeat, aliked-n16, disk, sift, ...).",
        ),
        _meta_option(
            "--fallback",
            type=click.Choice(["identity", "network", "matches"]),
            help="Fused backend, where the matcher is unsure: the identity (default), the voxel network, "
            "or the network with the matches that agree with it in 3-D.",
        ),
        _meta_option(
            "--precision",
            type=click.Choice(["auto", "fp32", "bf16"]),
            help="Matching backends: what the learned features and LightGlue compute in; auto "
            "(default): bf16 where the CPU has it natively, else fp32.",
        ),
        click.option("--device", default="cpu", show_default=True, type=click.Choice(["cpu", "cuda"])),
        click.option(
            "--no-timings",
            is_flag=True,
            help="Report timings as 0, so the same inputs give byte-identical JSON.",
        ),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _store_meta(ctx: click.Context, param: click.Parameter, value):
    """Keep an option shared by every estimating command in the context, not in each signature."""
    ctx.meta[f"dvm.{param.name}"] = value
    return value


def _estimator_config(weights, detector, rotation, device, no_timings=False, features=None):
    """The :class:`~dvmcli.config.EstimatorConfig` the shared options ask for (nothing built)."""
    from dataclasses import replace

    from dvmcli.config import EstimatorConfig

    meta = click.get_current_context().meta
    return replace(
        EstimatorConfig(), weights=weights, rotation=rotation, detector=detector, device=device,
        record_timings=not no_timings, features=features, fallback=meta.get("dvm.fallback"),
        precision=meta.get("dvm.precision"), detector_ranking=meta.get("dvm.ranking"),
        detector_weights=meta.get("dvm.detector_weights"), proposal_model=meta.get("dvm.proposal_model"),
        detector_second_stage=meta.get("dvm.second_stage"), detector_match_check=meta.get("dvm.match_check"),
        ranker_model=meta.get("dvm.ranker_model"),
        ref_detection="auto" if meta.get("dvm.detect_ref") else "never",
    )  # fmt: skip


def _estimator(weights, detector, rotation, device, no_timings=False, features=None):
    from dvmcli.api import Estimator

    config = _estimator_config(weights, detector, rotation, device, no_timings, features)
    return Estimator.from_pretrained(config=config)


class DvmGroup(click.Group):
    """A group whose every expected failure ends as one line and the contract's exit code."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        args = list(sys.argv[1:] if args is None else args)
        debug = "--debug" in args
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            click.echo(f"error: {_one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code if exc.exit_code in (1, 2) else 2)
        except click.exceptions.Abort:
            click.echo("error: aborted", err=True)
            sys.exit(130)
        except (DvmError, ValueError, OSError) as exc:
            if debug:
                raise
            click.echo(f"error: {_one_line(exc)}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("error: interrupted", err=True)
            sys.exit(130)
        except Exception as exc:  # a bug, but still one line for the user
            if debug:
                raise
            click.echo(
                f"error: internal error ({type(exc).__name__}): {_one_line(exc)} (--debug shows where)",
                err=True,
            )
            sys.exit(2)
        sys.exit(rv if isinstance(rv, int) else 0)


@click.group(cls=DvmGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dvm")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Relative pose of an unseen object from one reference photo (DVMNet++)."""
    from dvmcli.runtime import tune_allocator

    tune_allocator()
    ctx.obj = {"debug": debug}


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())
