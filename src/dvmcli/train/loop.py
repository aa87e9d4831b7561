"""The training loop: seeded, resumable, data-parallel under torchrun (gloo or NCCL)."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from dvmcli.geometry import geodesic_angle_deg
from dvmcli.rotation.checkpoint import load_official_state_dict, save_model
from dvmcli.rotation.network import (
    CONFIGS,
    DVMNet,
    DVMNetConfig,
    dvmnet_loss,
    normalise_images,
    surface_loss,
    token_match_loss,
)
from dvmcli.train.data import PairSampler, ViewSet
from dvmcli.train.pretext import CrossViewCompletion, completion_loss, masked_count, random_token_mask
from dvmcli.weights import load_state_dict

__all__ = ["TrainConfig", "evaluate_sampler", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """One training run (`dvm train` flags or a JSON config file)."""

    data: tuple[str, ...] = ()  # synth folders with views.jsonl (training split)
    val_data: tuple[str, ...] = ()  # synth folders for held-out validation (test split)
    out: str = "runs/lite"  # run folder: checkpoints, log, curves, final weights
    model: str = "lite"  # name in dvmcli.rotation.network.CONFIGS
    model_overrides: dict = field(default_factory=dict)  # DVMNetConfig fields to change (ablations)
    init: str | None = None  # weights to start from (path or bundled name)
    grow: bool = False  # init may be a shallower model: the blocks it lacks start as identities
    steps: int = 2000  # optimiser steps (in total, counting resumed ones)
    batch: int = 32  # pairs per step per process
    lr: float = 3e-4  # peak learning rate (AdamW)
    weight_decay: float = 0.05
    warmup: int = 200  # linear warm-up steps, then cosine decay to 5% of lr
    ae_weight: float = 1.0  # weight of the image + mask reconstruction loss L_ae
    corr_weight: float = 0.0  # weight of the voxel-correspondence loss (not in the paper; 0: off)
    corr_kind: str = "ce"  # its form: "ce" (cross-entropy of the assignment) or "l2" (expected position)
    surface_weight: float = 0.0  # weight of matching co-visible surface points (not in the paper)
    occupancy_weight: float = 0.0  # weight of objectness vs voxels the surface crosses (not in the paper)
    token_weight: float = 0.0  # weight of 2-D token matching of co-visible surface points (not in the paper)
    surface_points: int = 256  # surface samples per pair for those three losses
    pretext: bool = False  # a first stage: only encoder + cross-attention train (token, completion)
    completion_weight: float = 0.0  # pretext only: CroCo's masked cross-view completion (train.pretext)
    mask_ratio: float = 0.9  # share of the query's tokens masked for completion (CroCo's 0.9)
    curriculum_start_deg: float = 180.0  # cap on pair rotation at step 0 (180: no curriculum)
    curriculum_steps: int = 0  # steps over which the cap grows linearly to 180 degrees
    roll_prob: float = 0.0  # chance of an in-plane roll of the query crop (augmentation)
    temperature_start: float = 0.0  # >0: anneal the soft-assignment temperature from this to the config's
    temperature_steps: int = 0  # over these steps (geometric); a sharp start stalls learning from scratch
    grad_clip: float = 1.0
    seed: int = 0
    threads: int = 0  # torch threads per process; 0: leave torch's default
    log_every: int = 20
    val_every: int = 250
    val_pairs: int = 256
    ckpt_every: int = 250
    time_limit_s: float = 0.0  # stop (and save) after this wall time; 0: no limit


def _lr(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def _targets(batch: dict, key: str, mask_key: str) -> torch.Tensor:
    """(B, 4, S, S): the masked object image in [0, 1], then its mask."""
    img = batch[key].permute(0, 3, 1, 2).float() / 255
    m = batch[mask_key][:, None]
    return torch.cat((img * m, m), dim=1)


@torch.no_grad()
def evaluate_sampler(model: DVMNet, sampler: PairSampler, n: int, batch: int = 64) -> dict[str, float]:
    """Geodesic error (degrees, crop frames) on ``n`` fixed pairs of ``sampler``."""
    was = model.training
    model.eval()
    errs = []
    state = sampler.rng.bit_generator.state
    sampler.rng = np.random.default_rng(12345)  # the same pairs at every evaluation
    done = 0
    while done < n:
        b = sampler.batch(min(batch, n - done), jitter=False)
        dev = next(model.parameters()).device
        out = model(normalise_images(b["ref"]).to(dev), normalise_images(b["query"]).to(dev))
        errs.append(geodesic_angle_deg(out["rotation"].double().cpu(), b["R"].double()))
        done += b["R"].shape[0]
    sampler.rng.bit_generator.state = state
    model.train(was)
    e = torch.cat(errs).numpy()
    return {"mean_deg": float(e.mean()), "median_deg": float(np.median(e)),
            "acc15": float((e < 15).mean()), "acc30": float((e < 30).mean())}  # fmt: skip


def _plot(log: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    st = [r["step"] for r in log if "loss" in r]
    for key in ("loss", "rot", "ae", "corr", "surface", "occ", "token"):
        ys = [r[key] for r in log if key in r]
        if ys:
            ax[0].plot(st[: len(ys)], ys, label=key)
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].legend()
    ax[0].set_title("training loss")
    vs = [(r["step"], r["val"]["mean_deg"], r["val"]["median_deg"]) for r in log if "val" in r]
    if vs:
        s, m, md = zip(*vs, strict=True)
        ax[1].plot(s, m, "o-", label="mean")
        ax[1].plot(s, md, "s-", label="median")
        ax[1].legend()
    ax[1].set_xlabel("step")
    ax[1].set_ylabel("rotation error (deg)")
    ax[1].set_title("held-out pairs")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _losses_text(cfg: TrainConfig) -> str:
    if cfg.pretext:  # only the encoder and cross-attention train in this stage
        parts = [f"{w} x {name}" for w, name in ((cfg.token_weight, "token matching"),
                 (cfg.completion_weight, f"cross-view completion ({cfg.mask_ratio:g} of the query masked)"))
                 if w > 0]  # fmt: skip
        return " + ".join(parts) + " only (pretext stage: encoder + cross-attention)"
    extra = [(cfg.corr_weight, f"voxel correspondence ({cfg.corr_kind})"),
             (cfg.surface_weight, "surface matching"), (cfg.occupancy_weight, "surface occupancy"),
             (cfg.token_weight, "token matching")]  # fmt: skip
    return f"6D rotation + {cfg.ae_weight} x L_ae" + "".join(f" + {w} x {name}" for w, name in extra if w)


def _model_card(cfg: TrainConfig, mcfg: DVMNetConfig, log: list[dict], step: int, world: int = 1) -> str:
    """A short model card: data, recipe, steps, wall time, the latest held-out numbers."""
    last_val = next((r for r in reversed(log) if "val" in r), None)
    wall = log[-1]["wall_s"] if log else 0.0
    lines = [
        f"# DVMNet `{cfg.model}` trained by `dvm train`",
        "",
        f"- data: {', '.join(cfg.data)} (held-out: {', '.join(cfg.val_data) or 'none'})",
        f"- steps: {step} of {cfg.steps}, batch {cfg.batch} per process x {world} process(es), "
        f"lr {cfg.lr}, seed {cfg.seed}",
        f"- losses: {_losses_text(cfg)}"
        + (f"; query roll augmentation p={cfg.roll_prob}" if cfg.roll_prob else ""),
        f"- started from: {cfg.init or 'random initialisation'}"
        + (" (grown: blocks it lacks started as identities)" if cfg.init and cfg.grow else ""),
        f"- wall time of this run: {wall / 60:.1f} min",
        f"- model: {json.dumps(asdict(mcfg))}",
    ]
    if last_val:
        v = last_val["val"]
        lines.append(
            f"- held-out pairs at step {last_val['step']} ({cfg.val_pairs} pairs, crop frames): mean "
            f"{v['mean_deg']:.1f} deg, median {v['median_deg']:.1f} deg, Acc@30 {v['acc30']:.2f}"
        )
    return "\n".join(lines) + "\n"


def _save_ckpt(
    path: Path, model, opt, step: int, sampler: PairSampler, log: list[dict], completion=None
) -> None:
    state = {
        "model": model.state_dict(), "optim": opt.state_dict(), "step": torch.tensor(step),
        "torch_rng": torch.get_rng_state(),
        "np_rng": json.dumps(sampler.rng.bit_generator.state),
    }  # fmt: skip
    if completion is not None:  # the pretext's head: not in the network's weights, but resumed
        state["completion"] = completion.state_dict()
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    (path.parent / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))


class _Encoder(torch.nn.Module):
    """The network's encoder + cross-attention, and the completion head if the pretext has
    one, as one module (so DDP can wrap the pretext stage)."""

    def __init__(self, model: DVMNet, completion: CrossViewCompletion | None = None) -> None:
        super().__init__()
        self.model = model
        self.completion = completion

    def forward(self, ref: torch.Tensor, query: torch.Tensor, query_mask: torch.Tensor | None = None):
        """Tokens ``(B, N, enc_dim)`` of each view, and the predicted query patches
        ``(B, N, p*p*3)`` where a mask is given (else None)."""
        token = None if query_mask is None else self.completion.mask_token
        src, tgt = self.model.encode(ref, query, query_mask, token)
        return src, tgt, (None if query_mask is None else self.completion(tgt))


def train(cfg: TrainConfig, progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """Run (or resume) ``cfg``; returns a summary. Under torchrun each process
    trains on its own pair stream (seed + rank) and gradients are averaged."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    ddp = world > 1
    if ddp:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(
        f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    )
    torch.manual_seed(cfg.seed + rank)
    mcfg: DVMNetConfig = replace(CONFIGS[cfg.model], **cfg.model_overrides)
    if cfg.pretext and cfg.token_weight <= 0 and cfg.completion_weight <= 0:
        raise ValueError("pretext training needs token_weight > 0 or completion_weight > 0 (its only losses)")
    if cfg.completion_weight > 0 and not cfg.pretext:
        raise ValueError("completion_weight is a pretext loss: set pretext=True")
    if cfg.completion_weight > 0:
        masked_count(cfg.mask_ratio, mcfg.grid**2)  # ValueError: a ratio that masks none or all
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    model = DVMNet(mcfg)
    if cfg.init:
        from dvmcli.weights import resolve_weights

        # An ablation head (regression) on a trained encoder starts from its initialisation.
        load_official_state_dict(
            model, load_state_dict(resolve_weights(cfg.init).path), fresh=("reg_head.",), grow=cfg.grow
        )
    completion = None
    if cfg.completion_weight > 0:
        completion = CrossViewCompletion(mcfg.enc_dim, mcfg.patch_size).to(device)
    model.to(device)
    params = list(model.parameters()) + (list(completion.parameters()) if completion is not None else [])
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    use_surface = cfg.surface_weight > 0 or cfg.occupancy_weight > 0 or cfg.token_weight > 0
    n_surface = 4 * cfg.surface_points if use_surface else 0
    views = ViewSet.load([Path(d) for d in cfg.data], surface_points=n_surface)
    sampler = PairSampler(views, mcfg.img_size, seed=cfg.seed + 1000 * rank)
    sampler.roll_prob = cfg.roll_prob
    sampler.grid = mcfg.grid
    sampler.n_points = cfg.surface_points if use_surface else 0
    val = None
    if cfg.val_data and rank == 0:
        val = PairSampler(ViewSet.load([Path(d) for d in cfg.val_data]), mcfg.img_size, seed=7)
    step, log = 0, []
    ckpt = out / "last.pt"
    if ckpt.exists():
        st = torch.load(ckpt, map_location="cpu", weights_only=True)
        model.load_state_dict(st["model"])
        if completion is not None:
            if "completion" not in st:
                raise ValueError(f"{ckpt} has no completion head to resume; use a new --out")
            completion.load_state_dict(st["completion"])
        opt.load_state_dict(st["optim"])
        step = int(st["step"])
        torch.set_rng_state(st["torch_rng"])
        sampler.rng.bit_generator.state = json.loads(st["np_rng"])
        if (out / "log.jsonl").exists():
            log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines() if x.strip()]
    net = _Encoder(model, completion) if cfg.pretext else model
    if ddp:
        from torch.nn.parallel import DistributedDataParallel

        # In the pretext stage the decoder and heads get no gradient.
        net = DistributedDataParallel(net, find_unused_parameters=cfg.pretext)
    (out / "config.json").write_text(json.dumps({"train": asdict(cfg), "model": asdict(mcfg)}, indent=2))
    model.train()
    t_start = time.perf_counter()
    # A resumed run's wall time goes on from where its log stopped.
    wall0 = float(log[-1].get("wall_s", 0.0)) if log else 0.0
    t_log, n_pairs = time.perf_counter(), 0
    acc: dict[str, list[float]] = {}
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        if cfg.temperature_start > 0 and cfg.temperature_steps > 0:
            frac = min(1.0, step / cfg.temperature_steps)
            model.temperature_override = (
                cfg.temperature_start * (mcfg.temperature / cfg.temperature_start) ** frac
            )
        if cfg.curriculum_steps > 0:
            frac = min(1.0, step / cfg.curriculum_steps)
            sampler.max_angle_deg = cfg.curriculum_start_deg + frac * (180.0 - cfg.curriculum_start_deg)
        b = sampler.batch(cfg.batch)
        ref, query = normalise_images(b["ref"]).to(device), normalise_images(b["query"]).to(device)
        if cfg.pretext:
            mask = None
            if completion is not None:
                mask = random_token_mask(ref.shape[0], mcfg.grid**2, cfg.mask_ratio).to(device)
            src, tgt, pred = net(ref, query, mask)
            o = {"tokens_src": src, "tokens_tgt": tgt}
            loss, logs = torch.zeros((), device=device), {}
            if pred is not None:
                l_comp = completion_loss(pred, query, mask, mcfg.patch_size)
                loss = loss + cfg.completion_weight * l_comp
                logs["completion"] = float(l_comp.detach())
        else:
            o = net(ref, query)
            loss, logs = dvmnet_loss(
                o, b["R"].to(device), _targets(b, "ref", "ref_mask").to(device),
                _targets(b, "query", "query_mask").to(device), cfg.ae_weight, mcfg.patch_size,
                cfg.corr_weight, model.xyz, cfg.corr_kind,
            )  # fmt: skip
        pts = b["points"].to(device) if use_surface else None
        if cfg.token_weight > 0:
            l_tok, top1 = token_match_loss(o["tokens_src"], o["tokens_tgt"], pts, mcfg.grid)
            loss = loss + cfg.token_weight * l_tok
            logs["token"], logs["token_top1"] = float(l_tok.detach()), float(top1)
        if (cfg.surface_weight > 0 or cfg.occupancy_weight > 0) and "assign_log" in o:
            l_match, l_occ = surface_loss(o, pts, mcfg.grid, model.xyz)
            loss = loss + cfg.surface_weight * l_match + cfg.occupancy_weight * l_occ
            logs["surface"], logs["occ"] = float(l_match.detach()), float(l_occ.detach())
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            if torch.isfinite(gn):
                opt.step()
        with torch.no_grad():
            R_gt = b["R"].double()
            logs["identity_deg"] = float(geodesic_angle_deg(torch.eye(3, dtype=torch.float64), R_gt).mean())
        if "rotation" in o:
            logs["err_deg"] = float(geodesic_angle_deg(o["rotation"].detach().double().cpu(), R_gt).mean())
        step += 1
        n_pairs += cfg.batch * world
        for k, v in {"loss": float(loss.detach()), **logs}.items():
            acc.setdefault(k, []).append(v)
        if rank == 0 and (step % cfg.log_every == 0 or step == cfg.steps):
            dt = time.perf_counter() - t_log
            rec = {"step": step, **{k: float(np.mean(v)) for k, v in acc.items()},
                   "lr": _lr(cfg, step - 1), "pairs_per_s": n_pairs / max(dt, 1e-9),
                   "wall_s": wall0 + time.perf_counter() - t_start,
                   "max_angle_deg": sampler.max_angle_deg}  # fmt: skip
            acc, t_log, n_pairs = {}, time.perf_counter(), 0
            if val is not None and not cfg.pretext and (step % cfg.val_every == 0 or step == cfg.steps):
                rec["val"] = evaluate_sampler(model, val, cfg.val_pairs)
            log.append(rec)
            if progress:
                progress(step, cfg.steps, rec)
        over_time = bool(cfg.time_limit_s) and time.perf_counter() - t_start > cfg.time_limit_s
        if ddp:
            # Every process must stop at the same step, or the others hang in all-reduce.
            import torch.distributed as dist

            flag = torch.tensor([int(over_time)], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            over_time = bool(flag.item())
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == cfg.steps or over_time):
            _save_ckpt(ckpt, model, opt, step, sampler, log, completion)
            _plot(log, out / "loss.png")
            (out / "model_card.md").write_text(_model_card(cfg, mcfg, log, step, world))
            save_model(model, out / "model.safetensors", {"steps": str(step)})  # copies to the CPU
        if over_time:
            break
    model.temperature_override = None
    if ddp:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return {"steps": step, "out": str(out), "last": log[-1] if log else None, "model": model}
