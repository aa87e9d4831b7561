"""Cross-view completion (CroCo's pretext): masks, patches, the loss, the encoder's mask token."""

from __future__ import annotations

import pytest
import torch

from dvmcli.rotation.network import CONFIGS, DVMNet, patchify
from dvmcli.train.pretext import CrossViewCompletion, completion_loss, random_token_mask


def test_mask_has_exactly_the_share_asked_and_is_seeded():
    g = torch.Generator().manual_seed(0)
    m = random_token_mask(5, 64, 0.9, g)
    assert m.dtype == torch.bool and m.shape == (5, 64)
    assert m.sum(1).tolist() == [58] * 5  # round(0.9 * 64)
    assert not torch.equal(m[0], m[1])  # each row draws its own
    assert torch.equal(m, random_token_mask(5, 64, 0.9, torch.Generator().manual_seed(0)))
    for bad in (0.0, 1.0, -0.5, 0.001, 0.999):
        with pytest.raises(ValueError, match="mask ratio"):
            random_token_mask(2, 64, bad)


def test_patchify_puts_token_row_times_n_plus_col_in_row_col_channel_order():
    B, C, p, n = 2, 3, 4, 3
    img = torch.arange(B * C * (n * p) ** 2, dtype=torch.float32).reshape(B, C, n * p, n * p)
    t = patchify(img, p)
    assert t.shape == (B, n * n, p * p * C)
    row, col = 1, 2
    block = img[1, :, row * p : (row + 1) * p, col * p : (col + 1) * p]  # (C, p, p)
    assert torch.equal(t[1, row * n + col], block.permute(1, 2, 0).reshape(-1))
    with pytest.raises(ValueError, match="patches"):
        patchify(torch.zeros(1, 3, 10, 10), 4)


def test_completion_loss_counts_only_masked_patches_against_normalised_targets():
    torch.manual_seed(0)
    p = 4
    img = torch.rand(2, 3, 16, 16)
    tgt = patchify(img, p)
    tgt = (tgt - tgt.mean(-1, keepdim=True)) / (tgt.var(-1, keepdim=True) + 1e-6).sqrt()
    mask = random_token_mask(2, 16, 0.5, torch.Generator().manual_seed(1))
    assert completion_loss(tgt, img, mask, p).item() < 1e-10
    # What the head says about visible tokens does not matter ...
    noisy = tgt + 5.0 * (~mask)[..., None]
    assert completion_loss(noisy, img, mask, p).item() < 1e-10
    # ... about masked ones it does: predicting 0 (the patch mean) costs the target's unit variance.
    zero = completion_loss(torch.zeros_like(tgt), img, mask, p).item()
    assert zero == pytest.approx((p * p * 3 - 1) / (p * p * 3), rel=1e-3)
    # Brightness alone is normalised away.
    assert completion_loss(tgt, img * 0.5 + 0.2, mask, p).item() < 1e-6


def test_mask_token_replaces_the_masked_query_tokens_only():
    torch.manual_seed(0)
    cfg = CONFIGS["lite"].__class__(**{**CONFIGS["lite"].__dict__, "enc_depth": 1, "cross_depth": 1})
    net = DVMNet(cfg, pretrained_stem=False).eval()
    head = CrossViewCompletion(cfg.enc_dim, cfg.patch_size)
    ref, query = torch.randn(2, 3, 128, 128), torch.randn(2, 3, 128, 128)
    with torch.no_grad():
        plain = net.encode(ref, query)
        none = net.encode(ref, query, torch.zeros(2, 64, dtype=torch.bool), head.mask_token)
        mask = random_token_mask(2, 64, 0.9, torch.Generator().manual_seed(0))
        masked = net.encode(ref, query, mask, head.mask_token)
        # The query's content no longer reaches a fully masked query's tokens.
        full = torch.ones(2, 64, dtype=torch.bool)
        a = net.encode(ref, query, full, head.mask_token)[1]
        b = net.encode(ref, torch.randn(2, 3, 128, 128), full, head.mask_token)[1]
    assert torch.equal(plain[0], none[0]) and torch.equal(plain[1], none[1])
    assert not torch.allclose(plain[1], masked[1])
    assert torch.allclose(a, b)
    assert head(masked[1]).shape == (2, 64, 16 * 16 * 3)
