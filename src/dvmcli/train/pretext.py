"""Cross-view completion, CroCo's pretext (Weinzaepfel et al., 2022), on the DVMNet encoder.

Most of the query's tokens are masked; the reference is seen whole. The
query's tokens, visible ones and mask tokens alike, go through the shared
encoder and then the query's cross-attention blocks, which read the
reference's encoder tokens (CroCo's decoder role), and a linear head predicts
each masked patch's pixels. Rebuilding a patch the query does not show needs
the reference's view of the same surface, so the task asks for cross-view
correspondence without labels. Training only: the head and the mask token are
not part of the network and are not written to its weights.

Differences from CroCo, each for this small CPU model: masked tokens stay in
the sequence as a learned mask token (SimMIM's way, so every sample keeps the
same RoPE positions and batch shape) instead of being dropped from the
encoder, and the decoder is the network's own cross-attention blocks rather
than a separate one.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dvmcli.rotation.network import patchify

__all__ = ["CrossViewCompletion", "completion_loss", "masked_count", "random_token_mask"]


class CrossViewCompletion(nn.Module):
    """The mask token ``(enc_dim,)`` and the pixel head ``(B, N, enc_dim)`` -> ``(B, N, p*p*3)``."""

    def __init__(self, enc_dim: int, patch_size: int) -> None:
        super().__init__()
        self.mask_token = nn.Parameter(torch.zeros(enc_dim))
        nn.init.normal_(self.mask_token, std=0.02)  # as MAE / CroCo initialise theirs
        self.head = nn.Sequential(nn.LayerNorm(enc_dim, eps=1e-6), nn.Linear(enc_dim, 3 * patch_size**2))

    def forward(self, tokens: Tensor) -> Tensor:
        return self.head(tokens)


def masked_count(ratio: float, tokens: int) -> int:
    """How many of ``tokens`` a mask ratio hides: ``round(ratio * tokens)``.

    Raises ValueError unless ``0 < ratio < 1`` masks at least one token and leaves one visible.
    """
    k = round(float(ratio) * tokens)
    if not 0 < ratio < 1 or not 0 < k < tokens:
        raise ValueError(f"mask ratio {ratio} masks none or all of the {tokens} query tokens")
    return k


def random_token_mask(
    batch: int, tokens: int, ratio: float, generator: torch.Generator | None = None
) -> Tensor:
    """``(batch, tokens)`` bool, exactly :func:`masked_count` True per row, drawn uniformly
    (ValueError for a ratio that masks none or all)."""
    k = masked_count(ratio, tokens)
    order = torch.rand(batch, tokens, generator=generator).argsort(dim=1)
    mask = torch.zeros(batch, tokens, dtype=torch.bool)
    mask.scatter_(1, order[:, :k], True)
    return mask


def completion_loss(pred: Tensor, images: Tensor, mask: Tensor, patch: int) -> Tensor:
    """Mean squared error of the masked patches, each target normalised by its own mean and
    standard deviation (MAE's and CroCo's ``norm_pix_loss``: texture, not brightness).

    ``pred`` ``(B, N, p*p*3)``; ``images`` ``(B, 3, S, S)`` (any fixed normalisation); ``mask``
    ``(B, N)`` bool, True where the token was masked. Visible tokens do not count.
    """
    target = patchify(images, patch)
    mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
    target = (target - mean) / (var + 1e-6).sqrt()
    per_token = (pred - target).square().mean(-1)
    m = mask.to(per_token.dtype)
    return (per_token * m).sum() / m.sum().clamp_min(1.0)
