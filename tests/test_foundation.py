"""Foundation-model detector backends on tiny random models the tests save and reload offline."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from dvmcli.cli import cli
from tests.conftest import EXAMPLES

tf = pytest.importorskip("transformers", reason="the [foundation] extra (transformers) is not installed")

from dvmcli.detect.foundation import DINOv2Embedder, FoundationDetector  # noqa: E402


def _randomise(model: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)


@pytest.fixture(scope="module")
def dino(tmp_path_factory):
    """A tiny Dinov2Model as a transformers folder, and its weights in facebookresearch's layout."""
    d = tmp_path_factory.mktemp("dino")
    cfg = tf.Dinov2Config(hidden_size=64, num_hidden_layers=2, num_attention_heads=1, mlp_ratio=2,
                          image_size=56, patch_size=14)  # fmt: skip
    model = tf.Dinov2Model(cfg).eval()
    _randomise(model)
    model.save_pretrained(d / "hf")
    sd = model.state_dict()
    ours = {"cls_token": sd["embeddings.cls_token"], "mask_token": sd["embeddings.mask_token"],
            "pos_embed": sd["embeddings.position_embeddings"],
            "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
            "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
            "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"],
            "head.weight": torch.zeros(3)}  # fmt: skip
    for n in range(2):
        pre = f"encoder.layer.{n}."
        att = [k for k in sd if k.startswith(pre + "attention.")]
        qkv = [sorted(k for k in att if part in k and k.endswith(".weight"))[0] for part in ("q", "k", "v")]
        ours[f"blocks.{n}.attn.qkv.weight"] = torch.cat([sd[k] for k in qkv])
        ours[f"blocks.{n}.attn.qkv.bias"] = torch.cat([sd[k.replace(".weight", ".bias")] for k in qkv])
        proj = next(k for k in att if ("o_proj" in k or "output.dense" in k) and k.endswith(".weight"))
        ours[f"blocks.{n}.attn.proj.weight"] = sd[proj]
        ours[f"blocks.{n}.attn.proj.bias"] = sd[proj.replace(".weight", ".bias")]
        ours[f"blocks.{n}.ls1.gamma"] = sd[pre + "layer_scale1.lambda1"]
        ours[f"blocks.{n}.ls2.gamma"] = sd[pre + "layer_scale2.lambda1"]
        for name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
            for kind in ("weight", "bias"):
                ours[f"blocks.{n}.{name}.{kind}"] = sd[f"{pre}{name}.{kind}"]
    torch.save(ours, d / "dinov2_tiny.pth")
    return d


@pytest.fixture(scope="module")
def owl(tmp_path_factory):
    import json

    d = tmp_path_factory.mktemp("owl")
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in "abcdefghijklmnopqrstuvwxyz":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (d / "vocab.json").write_text(json.dumps(vocab))
    (d / "merges.txt").write_text("#version: 0.2\n")
    tok = tf.CLIPTokenizer(vocab_file=str(d / "vocab.json"), merges_file=str(d / "merges.txt"))
    cfg = tf.Owlv2Config(
        text_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                         vocab_size=len(vocab), max_position_embeddings=16, bos_token_id=0, eos_token_id=1,
                         pad_token_id=1),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=64, patch_size=16),
        projection_dim=32,
    )  # fmt: skip
    model = tf.Owlv2ForObjectDetection(cfg).eval()
    _randomise(model, 1)
    model.save_pretrained(d / "owlv2")
    proc = tf.Owlv2Processor(image_processor=tf.Owlv2ImageProcessorPil(size={"height": 64, "width": 64}),
                             tokenizer=tok)  # fmt: skip
    proc.save_pretrained(d / "owlv2")
    return d / "owlv2"


@pytest.fixture(scope="module")
def grounding_dino(tmp_path_factory):
    d = tmp_path_factory.mktemp("gd")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "red", "mug", "duck", "object", "yellow"]
    tok = tf.BertTokenizer(vocab={w: i for i, w in enumerate(words)})
    back = tf.SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4,
                         image_size=64, out_features=["stage2", "stage3", "stage4"])  # fmt: skip
    text = tf.BertConfig(vocab_size=len(words), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=64)  # fmt: skip
    cfg = tf.GroundingDinoConfig(
        backbone_config=back, text_config=text, d_model=32, encoder_layers=1, decoder_layers=2,
        encoder_ffn_dim=64, decoder_ffn_dim=64, encoder_attention_heads=2, decoder_attention_heads=2,
        num_queries=20, num_feature_levels=4, max_text_len=32, encoder_n_points=2, decoder_n_points=2,
    )  # fmt: skip
    tf.GroundingDinoForObjectDetection(cfg).eval().save_pretrained(d / "gdino")
    ip = tf.GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96})
    tf.GroundingDinoProcessor(image_processor=ip, tokenizer=tok).save_pretrained(d / "gdino")
    return d / "gdino"


def test_dinov2_original_layout_loads_to_the_same_features(dino, rng):
    crops = [rng.integers(0, 256, (40 + 7 * i, 50, 3), dtype=np.uint8) for i in range(3)]
    a = DINOv2Embedder(dino / "hf", crop_size=56)(crops)
    b = DINOv2Embedder(dino / "dinov2_tiny.pth", crop_size=56)(crops)
    assert a.shape == (3, 64)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.norm(dim=1), torch.ones(3))


def test_dinov2_refuses_other_files(tmp_path):
    from dvmcli.errors import WeightsError

    torch.save({"weight": torch.zeros(2)}, tmp_path / "x.pth")
    with pytest.raises(WeightsError, match="not a facebookresearch DINOv2"):
        DINOv2Embedder(tmp_path / "x.pth")


@pytest.mark.parametrize("kind", ["owl", "grounding_dino"])
def test_foundation_detector_ranks_by_prompt_reference_or_both(kind, dino, request, rng):
    folder = request.getfixturevalue(kind)
    img = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
    ref = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    by = {r: FoundationDetector(proposals=str(folder), ranker=str(dino / "hf"), ranking=r)
          for r in ("prompt", "reference", "both")}  # fmt: skip
    dets = {r: d(img, prompt="red mug", reference=ref) for r, d in by.items()}
    for d in dets.values():
        x0, y0, x1, y1 = d.xyxy
        assert d.source == "detector" and 0 <= x0 < x1 <= 90 and 0 <= y0 < y1 <= 60
        assert all(p["similarity"] is not None for p in d.proposals)
    props = dets["prompt"].proposals
    assert dets["prompt"].score == max(p["score"] for p in props)
    assert dets["reference"].similarity == max(p["similarity"] for p in dets["reference"].proposals)
    both = dets["both"].proposals
    keys = [p["similarity"] + 0.5 * p["score"] for p in both]
    assert keys == sorted(keys, reverse=True)


def test_foundation_needs_its_models_and_says_so(owl, tmp_path):
    duck = EXAMPLES / "duck"
    base = ["estimate", str(duck / "ref.png"), str(duck / "query.png"), "--features", "xfeat"]
    r = CliRunner().invoke(cli, [*base, "--detector", "foundation"])
    assert r.exit_code == 2 and "needs --proposal-model" in r.output
    r = CliRunner().invoke(cli, [*base, "--detector", "foundation", "--proposal-model", str(tmp_path)])
    assert r.exit_code == 2 and "not a model folder" in r.output
    r = CliRunner().invoke(cli, [*base, "--proposal-model", str(owl)])
    assert r.exit_code == 2 and "--proposal-model do(es) not apply to the 'lite' detector" in r.output
    r = CliRunner().invoke(
        cli, [*base, "--detector", "foundation", "--proposal-model", str(owl), "--prompt", "duck"]
    )
    assert r.exit_code == 0, r.output
    assert '"source": "detector"' in r.output
