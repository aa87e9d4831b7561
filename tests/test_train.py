"""Training: a few steps run and save, resume continues, DDP on gloo keeps replicas equal."""

from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from click.testing import CliRunner

from dvmcli.cli import cli
from dvmcli.rotation.checkpoint import load_model
from dvmcli.synth.dataset import SynthConfig, synthesise
from dvmcli.train.loop import TrainConfig, train

SMALL = {"enc_depth": 1, "cross_depth": 1, "dec_depth": 1, "img_size": 64}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    synthesise(d, SynthConfig(split="train", objects=3, views=3, size=64, workers=1, seed=3))
    return d


def test_train_saves_and_resumes(tmp_path, data):
    cfg = TrainConfig(
        data=(str(data),),
        val_data=(str(data),),
        out=str(tmp_path / "run"),
        model_overrides=SMALL,
        steps=4,
        batch=2,
        log_every=2,
        val_every=4,
        val_pairs=4,
        ckpt_every=2,
        warmup=1,
        corr_weight=1.0,
    )
    s = train(cfg)
    assert s["steps"] == 4
    run = tmp_path / "run"
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4] and "val" in log[-1] and "corr" in log[-1]
    assert (run / "loss.png").stat().st_size > 1000
    assert "held-out pairs at step 4" in (run / "model_card.md").read_text()
    m = load_model(run / "model.safetensors")
    assert m.cfg.img_size == 64
    s2 = train(TrainConfig(**{**cfg.__dict__, "steps": 6}))
    assert s2["steps"] == 6
    log2 = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert len(log2) == 3
    # Wall time accumulates across the resume instead of restarting.
    assert log2[2]["wall_s"] > log2[1]["wall_s"]


def test_train_cli_validates(tmp_path, data):
    r = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "no training data" in r.stderr
    r = CliRunner().invoke(cli, ["train", "--data", str(data), "--set", "nope=1"])
    assert r.exit_code == 2 and "FIELD=VALUE" in r.stderr
    r = CliRunner().invoke(cli, ["train", "--data", str(data), "--grow"])
    assert r.exit_code == 2 and "--grow" in r.stderr and "--init" in r.stderr
    r = CliRunner().invoke(
        cli,
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(tmp_path / "r"),
            "--steps",
            "2",
            "--batch",
            "2",
            "--set",
            "enc_depth=1",
            "--set",
            "img_size=64",
            "--set",
            "head=regression",
        ],
    )
    assert r.exit_code == 0, r.output
    assert load_model(tmp_path / "r" / "model.safetensors").cfg.head == "regression"


def _worker(rank, world, port, data, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank))
    torch.set_num_threads(1)
    cfg = TrainConfig(
        data=(data,), out=out, model_overrides=SMALL, steps=3, batch=2, log_every=1, ckpt_every=3, warmup=1
    )
    s = train(cfg)
    torch.save(
        {k: v.detach().clone() for k, v in s["model"].state_dict().items()}, f"{result_dir}/rank{rank}.pt"
    )


def test_ddp_two_processes_on_gloo(tmp_path, data):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_worker, args=(2, port, str(data), str(tmp_path / "run"), str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k)
    # Rank 0's initial weights (seed 0) were broadcast, then both ranks took the same steps.
    from dataclasses import replace

    from dvmcli.rotation.network import CONFIGS, DVMNet

    torch.manual_seed(0)
    fresh = DVMNet(replace(CONFIGS["lite"], **SMALL)).state_dict()
    assert not torch.equal(fresh["encoder_embed.weight"], a["encoder_embed.weight"])
    assert (tmp_path / "run" / "model.safetensors").exists()


def test_roll_crop_moves_pixels_as_the_camera_roll_does():
    import numpy as np

    from dvmcli.train.data import roll_crop

    S = 64
    img = np.zeros((S, S, 3), np.uint8)
    img[10:14, 40:44] = 255  # a blob centred at (42, 12)
    out, _, Rz = roll_crop(img, np.zeros((S, S), np.uint8), np.pi / 2)
    ys, xs = np.nonzero(out[..., 0] > 128)
    K = np.array([[50.0, 0, S / 2], [0, 50.0, S / 2], [0, 0, 1]])
    u = K @ Rz @ np.linalg.solve(K, [42.0, 12.0, 1.0])
    np.testing.assert_allclose([xs.mean() + 0.5, ys.mean() + 0.5], u[:2] / u[2], atol=0.5)


def test_sample_surface_lies_on_the_mesh():
    from dvmcli.train.data import sample_surface

    # A unit cube's 12 triangles: every sample has one coordinate at +-1.
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
    P = sample_surface(V, F, 2000, np.random.default_rng(0))
    assert P.shape == (2000, 3)
    np.testing.assert_allclose(np.abs(P).max(axis=1), 1.0, atol=1e-12)
    assert (np.abs(P) <= 1 + 1e-12).all()
    # Area-uniform: each of the 6 faces gets about a sixth.
    axis = np.argmax(np.abs(P), axis=1)
    face = axis * 2 + (P[np.arange(2000), axis] > 0)
    assert np.bincount(face, minlength=6).min() > 250


@pytest.mark.parametrize("roll", [0.0, 1.0])
def test_surface_points_follow_the_crop_rotation(data, roll):
    """The same mesh points in the reference and query voxel frames differ by the
    batch's crop-frame rotation (up to perspective and box jitter), rolled or not."""
    from pathlib import Path

    from dvmcli.geometry import geodesic_angle_deg
    from dvmcli.train.data import PairSampler, ViewSet

    views = ViewSet.load([Path(data)], surface_points=800)
    s = PairSampler(views, 64, seed=1)
    s.grid, s.n_points, s.roll_prob = 4, 256, roll
    b = s.batch(6)
    assert b["points"].shape == (6, 256, 8)
    on_mask = []
    for i in range(6):
        P = b["points"][i].double().numpy()
        A, B = P[:, :3] - P[:, :3].mean(0), P[:, 3:6] - P[:, 3:6].mean(0)
        U, _, Vt = np.linalg.svd(A.T @ B)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = torch.from_numpy(Vt.T @ D @ U.T)[None]
        assert float(geodesic_angle_deg(R, b["R"][i : i + 1].double())) < 6.0
        vis = P[:, 6] > 0
        assert 0.15 < vis.mean() < 0.95  # about the front half of a closed surface
        # Visible reference points project onto the reference mask (within a pixel: at 64 px the
        # thin parts of a mesh are a pixel or two wide, and the crop is resampled). Not all of them:
        # a quarter of the views have an occluder, which hides part of the object from its mask.
        from scipy.ndimage import binary_dilation

        uv = (P[vis, :2] / (4 / 3) * 32 + 32).astype(int).clip(0, 63)
        mask = binary_dilation(b["ref_mask"][i].numpy() > 0.5)
        on_mask.append(mask[uv[:, 1], uv[:, 0]].mean())
    # A wrong projection puts about the mask's share of the crop (0.2-0.35) on it.
    assert np.median(on_mask) > 0.9 and min(on_mask) > 0.6


def test_train_with_surface_losses(tmp_path, data):
    cfg = TrainConfig(data=(str(data),), out=str(tmp_path / "run"), model_overrides=SMALL, steps=2,
                      batch=2, log_every=1, warmup=1, surface_weight=1.0, occupancy_weight=1.0,
                      surface_points=32)  # fmt: skip
    train(cfg)
    log = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["surface"]) and r["occ"] > 0 for r in log)
    assert "surface matching" in (tmp_path / "run" / "model_card.md").read_text()


def test_pretext_stage_trains_the_encoder_only(tmp_path, data):
    from dvmcli.rotation.network import DVMNet

    cfg = TrainConfig(data=(str(data),), out=str(tmp_path / "pre"), model_overrides=SMALL, steps=2,
                      batch=2, log_every=1, warmup=1, token_weight=1.0, pretext=True,
                      surface_points=32)  # fmt: skip
    s = train(cfg)
    log = [json.loads(x) for x in (tmp_path / "pre" / "log.jsonl").read_text().splitlines()]
    assert all("token" in r and 0 <= r["token_top1"] <= 1 and "err_deg" not in r for r in log)
    trained = s["model"]
    torch.manual_seed(cfg.seed)  # as train() does before building the model
    fresh = DVMNet(trained.cfg)
    # The encoder moved; the decoder (no gradient in this stage) kept its initial values.
    assert not torch.equal(trained.backbone.patch_embed.proj.weight, fresh.backbone.patch_embed.proj.weight)
    assert torch.equal(trained.prediction_head[1].weight, fresh.prediction_head[1].weight)
    # A second stage starts from it.
    train(TrainConfig(data=(str(data),), out=str(tmp_path / "full"), model_overrides=SMALL, steps=1, batch=2,
                      init=str(tmp_path / "pre" / "model.safetensors"), surface_weight=1.0,
                      token_weight=0.5, surface_points=32))  # fmt: skip
    with pytest.raises(ValueError, match="token_weight"):
        train(TrainConfig(data=(str(data),), out=str(tmp_path / "x"), model_overrides=SMALL, pretext=True))
    r = CliRunner().invoke(cli, ["train", "--data", str(data), "--out", str(tmp_path / "y"), "--pretext"])
    assert r.exit_code == 2 and "--token-weight" in r.stderr and "--completion-weight" in r.stderr


def test_completion_pretext_trains_the_encoder_and_resumes_its_head(tmp_path, data):
    from dvmcli.rotation.network import DVMNet

    base = {"data": (str(data),), "model_overrides": SMALL}
    cfg = TrainConfig(data=(str(data),), out=str(tmp_path / "croco"), model_overrides=SMALL, steps=2,
                      batch=2, log_every=1, warmup=1, completion_weight=1.0, pretext=True,
                      ckpt_every=1)  # fmt: skip
    s = train(cfg)
    log = [json.loads(x) for x in (tmp_path / "croco" / "log.jsonl").read_text().splitlines()]
    assert all(r["completion"] > 0 and "token" not in r and "err_deg" not in r for r in log)
    assert (
        "cross-view completion (0.9 of the query masked)"
        in (tmp_path / "croco" / "model_card.md").read_text()
    )
    trained = s["model"]
    torch.manual_seed(cfg.seed)
    fresh = DVMNet(trained.cfg)
    assert not torch.equal(trained.backbone.patch_embed.proj.weight, fresh.backbone.patch_embed.proj.weight)
    assert torch.equal(trained.prediction_head[1].weight, fresh.prediction_head[1].weight)
    # The head is in the checkpoint (not in the network's weights) and a resume goes on from it.
    st = torch.load(tmp_path / "croco" / "last.pt", weights_only=True)
    assert set(st["completion"]) == {
        "mask_token",
        "head.0.weight",
        "head.0.bias",
        "head.1.weight",
        "head.1.bias",
    }
    from safetensors.torch import load_file

    assert not any("mask_token" in k for k in load_file(tmp_path / "croco" / "model.safetensors"))
    assert train(TrainConfig(**{**cfg.__dict__, "steps": 3}))["steps"] == 3
    # A run folder without the head cannot resume as a completion run.
    train(TrainConfig(data=(str(data),), out=str(tmp_path / "tok"), model_overrides=SMALL, steps=1, batch=2,
                      token_weight=1.0, pretext=True, surface_points=32))  # fmt: skip
    with pytest.raises(ValueError, match="no completion head"):
        train(TrainConfig(**base, out=str(tmp_path / "tok"), steps=2, completion_weight=1.0, pretext=True))
    with pytest.raises(ValueError, match="pretext loss"):
        train(TrainConfig(**base, out=str(tmp_path / "x"), completion_weight=1.0))
    with pytest.raises(ValueError, match="mask ratio"):
        train(
            TrainConfig(**base, out=str(tmp_path / "x2"), pretext=True, completion_weight=1, mask_ratio=0.999)
        )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--completion-weight", "1"], "--pretext"),
        (["--pretext", "--completion-weight", "1", "--mask-ratio", "0.999"], "masks none or all"),
        (["--pretext", "--completion-weight", "1", "--mask-ratio", "1.5"], "--mask-ratio"),
    ],
)
def test_train_cli_rejects_bad_completion_settings(tmp_path, data, args, message):
    r = CliRunner().invoke(cli, ["train", "--data", str(data), "--out", str(tmp_path / "z"), *args])
    assert r.exit_code == 2 and message in r.stderr
    assert not (tmp_path / "z" / "last.pt").exists()
