"""Loading DVMNet weights: the released checkpoint and this project's own files."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch

from dvmcli.errors import WeightsError
from dvmcli.rotation.network import CONFIGS, DVMNet, DVMNetConfig, config_from_dict
from dvmcli.weights import load_state_dict, resolve_weights, safetensors_metadata, state_part

__all__ = ["load_model", "load_official_state_dict", "save_model"]

# Keys of the released checkpoint that DVMNet's forward never reads: CroCo's
# pretraining decoder and an unused SVD-head parameter. Their shapes depend on
# the CroCo config, so they are dropped whatever they hold.
_UNUSED = re.compile(
    r"^(backbone\.(decoder_embed|dec_blocks|dec_norm|prediction_head|mask_token)|svd_head\.bin_score)"
)
META_KEY = "dvmnet_config"  # safetensors metadata entry holding the config as JSON

# Residual block lists of DVMNet, and the last layer of each residual branch in a block.
_BLOCK_LISTS = ("backbone.enc_blocks.", "cross_att_blocks_src.", "cross_att_blocks_tgt.", "dec_blocks.")
_BRANCH_OUTPUTS = ("attn.proj.", "cross_attn.proj.", "mlp.fc2.")


def _strip(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    if any(k.startswith("model.") for k in sd):
        sd = state_part(sd, "model.")
    return {k: v for k, v in sd.items() if not _UNUSED.match(k)}


def _trailing_blocks(own: dict, sd: dict) -> tuple[str, ...]:
    """Prefixes (``"dec_blocks.2."``) of the model's blocks (keys ``own``) that come
    after the last block the weights ``sd`` hold, in each block list."""

    def indices(keys, lst: str) -> set[int]:
        return {int(k[len(lst) :].split(".")[0]) for k in keys if k.startswith(lst)}

    out = []
    for lst in _BLOCK_LISTS:
        have = indices(sd, lst)
        start = max(have) + 1 if have else 0
        out += [f"{lst}{i}." for i in sorted(indices(own, lst)) if i >= start]
    return tuple(out)


def load_official_state_dict(
    model: DVMNet, obj: dict, fresh: tuple[str, ...] = (), grow: bool = False
) -> list[str]:
    """Load a released DVMNet checkpoint (``{"state_dict": {"model.*": ...}}``, a
    Lightning .ckpt) or a plain state dict into ``model``, ignoring unused keys.

    ``fresh``: key prefixes the weights may lack (a head added on top of a
    trained encoder when fine-tuning); those keep their initialisation and are
    returned. Everything else must be present.

    ``grow``: the weights may come from a shallower model of the same widths;
    the blocks they lack at the end of the encoder, cross-attention or decoder
    start as identities (the last layer of each residual branch zeroed), so the
    grown model computes what the weights did and training goes on from there.

    Raises:
        WeightsError: keys the model needs are missing, or shapes differ.
    """
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else obj
    sd = _strip({k: v for k, v in sd.items() if isinstance(v, torch.Tensor)})
    own = model.state_dict()
    grown = _trailing_blocks(own, sd) if grow else ()
    fresh = tuple(fresh) + grown
    absent = sorted(set(own) - set(sd))
    kept = [k for k in absent if k.startswith(fresh)]  # str.startswith(()) is False
    missing = [k for k in absent if not k.startswith(fresh)]
    unexpected = sorted(set(sd) - set(own))
    bad = [k for k in set(own) & set(sd) if own[k].shape != sd[k].shape]
    if missing or bad:
        detail = f"missing {missing[:3]}" if missing else f"shape mismatch at {sorted(bad)[:3]}"
        raise WeightsError(f"weights do not fit the {model.cfg.img_size}px DVMNet config: {detail}")
    if unexpected:
        raise WeightsError(f"weights hold keys this DVMNet config lacks: {unexpected[:3]}")
    model.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in sd.items()}}, strict=True)
    if grown:
        with torch.no_grad():
            for name, p in model.named_parameters():
                pre = next((g for g in grown if name.startswith(g)), None)
                if pre is not None and name[len(pre) :].startswith(_BRANCH_OUTPUTS):
                    p.zero_()
    return kept


def _infer_config(sd: dict[str, torch.Tensor]) -> DVMNetConfig:
    """The released layout is croco-b; anything else must carry its config."""
    sd = _strip(sd)
    w = sd.get("backbone.patch_embed.proj.weight")
    if w is not None and tuple(w.shape) == (768, 3, 16, 16) and "encoder_embed.weight" in sd:
        if tuple(sd["encoder_embed.weight"].shape) == (910, 768):
            return CONFIGS["croco-b"]
    raise WeightsError("weights carry no DVMNet config and are not the released croco-b layout")


def load_model(path_or_name: str | os.PathLike, config: str | DVMNetConfig | None = None,
               device: str = "cpu") -> DVMNet:  # fmt: skip
    """A ready DVMNet (eval mode) from a weights path or bundled name.

    The config comes from ``config`` (a name in ``CONFIGS`` or an object), else
    from the file's safetensors metadata, else the released croco-b layout.
    The model takes ``(ref, query)`` as ``(B, 3, H, W)`` ImageNet-normalised
    tensors and returns ``out["rotation"]`` ``(B, 3, 3)`` with voxel weights
    and reconstructed masks.
    """
    rw = resolve_weights(path_or_name)
    sd = load_state_dict(rw.path)
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"unknown DVMNet config {config!r}; valid names: {', '.join(sorted(CONFIGS))}")
        cfg = CONFIGS[config]
    elif isinstance(config, DVMNetConfig):
        cfg = config
    else:
        meta = safetensors_metadata(rw.path)
        cfg = config_from_dict(json.loads(meta[META_KEY])) if META_KEY in meta else _infer_config(sd)
    model = DVMNet(cfg, pretrained_stem=False)  # the checkpoint holds the stem
    load_official_state_dict(model, sd)
    model.weights_name, model.sha256 = rw.name, rw.sha256
    return model.to(device).eval()


def save_model(model: DVMNet, path: str | os.PathLike, extra: dict[str, str] | None = None) -> None:
    """Write ``model`` as safetensors with its config in the metadata (atomically)."""
    from dataclasses import asdict

    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {META_KEY: json.dumps(asdict(model.cfg)), **(extra or {})}
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = path.with_suffix(".tmp.safetensors")
    save_file(sd, str(tmp), metadata=meta)
    os.replace(tmp, path)
