"""Foundation-model detector backends through ``transformers`` (extra ``[foundation]``), from local files.

Nothing is downloaded: every model loads from a path the user names
(``local_files_only``), as saved by ``save_pretrained`` or as released.

- Proposals conditioned on the prompt: OWLv2 (``Owlv2ForObjectDetection``) or
  GroundingDINO (``GroundingDinoForObjectDetection``), from a folder with its
  ``config.json``, weights and processor files (the tokenizer reads the prompt).
- Re-ranking: DINOv2, the paper's choice. A transformers folder
  (``Dinov2Model``) or the original facebookresearch state dict (a ``.pth`` or
  ``.safetensors`` file with ``blocks.N.attn.qkv`` keys), converted on load.
  A crop's feature is the mean of its patch tokens (the paper averages them);
  the similarity is their cosine.

Ranking (``ranking``): "prompt" keeps the proposal model's order, "reference"
orders by DINOv2 similarity alone, "both" (default) by similarity plus half
the prompt score. Boxes are xyxy pixels of the image given.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dvmcli.detect.base import DETECTORS, Detection
from dvmcli.errors import InputError, WeightsError

__all__ = ["DINOv2Embedder", "FoundationDetector", "PromptProposals", "convert_dinov2_state_dict"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _transformers():
    try:
        import transformers
    except ImportError:
        raise InputError(
            "foundation-model backends need transformers: pip install 'dvmcli[foundation]'"
        ) from None
    transformers.logging.set_verbosity_error()  # its torchvision fallback notes are not the user's concern
    return transformers


def _folder(path, what: str) -> Path:
    p = Path(path).expanduser()
    if not p.is_dir() or not (p / "config.json").is_file():
        raise InputError(f"{what}: {p} is not a model folder (no config.json); save one with save_pretrained")
    return p


class PromptProposals:
    """Text-conditioned boxes from a local OWLv2 or GroundingDINO folder."""

    KINDS = {"owlv2": "Owlv2ForObjectDetection", "grounding-dino": "GroundingDinoForObjectDetection"}

    def __init__(self, path, max_proposals: int = 20):
        tf = _transformers()
        folder = _folder(path, "proposal model")
        cfg = tf.AutoConfig.from_pretrained(folder, local_files_only=True)
        if cfg.model_type not in self.KINDS:
            raise InputError(
                f"proposal model {folder}: model_type {cfg.model_type!r}; valid: {', '.join(self.KINDS)}"
            )
        self.kind = cfg.model_type
        try:
            self.processor = tf.AutoProcessor.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError, TypeError) as exc:
            raise InputError(f"proposal model {folder}: no usable processor files ({exc})") from None
        self.model = getattr(tf, self.KINDS[self.kind]).from_pretrained(folder, local_files_only=True).eval()
        self.max_proposals = int(max_proposals)
        self.name = folder.name

    @torch.inference_mode()
    def __call__(self, image: np.ndarray, prompt: str) -> tuple[np.ndarray, np.ndarray]:
        """Boxes ``(N, 4)`` xyxy px of ``image`` and prompt scores ``(N,)`` in [0, 1], best first."""
        h, w = image.shape[:2]
        if self.kind == "owlv2":
            inp = self.processor(text=[[prompt]], images=image, return_tensors="pt")
            out = self.model(**inp)
            scores = torch.sigmoid(out.logits[0]).max(-1).values
            side = float(max(h, w))  # OWLv2 pads the image to a square (bottom, right) before resizing
            cx, cy, bw, bh = (out.pred_boxes[0] * side).unbind(-1)
        else:
            text = prompt.strip().lower()
            text = text if text.endswith(".") else text + "."  # GroundingDINO's phrase convention
            inp = self.processor(images=image, text=text, return_tensors="pt")
            out = self.model(**inp)
            n_tok = int(inp["attention_mask"][0].sum())
            scores = torch.sigmoid(out.logits[0, :, :n_tok]).max(-1).values
            boxes = out.pred_boxes[0]
            cx, cy, bw, bh = boxes[:, 0] * w, boxes[:, 1] * h, boxes[:, 2] * w, boxes[:, 3] * h
        xyxy = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1).double()
        xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clamp(0, w)
        xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clamp(0, h)
        ok = ((xyxy[:, 2] - xyxy[:, 0]) >= 2) & ((xyxy[:, 3] - xyxy[:, 1]) >= 2)
        xyxy, scores = xyxy[ok], scores[ok].double()
        order = scores.argsort(descending=True)[: self.max_proposals]
        return xyxy[order].numpy(), scores[order].numpy()


def convert_dinov2_state_dict(state: dict[str, torch.Tensor], target_keys) -> dict[str, torch.Tensor]:
    """facebookresearch DINOv2 keys (``blocks.N.attn.qkv``, ``ls1.gamma``, ...) -> transformers' Dinov2Model.

    ``target_keys``: the keys of the model to load into, so both of transformers'
    attention layouts (``attention.q_proj`` and the older ``attention.attention.query``)
    are served.
    """
    target = set(target_keys)
    old_layout = any(".attention.attention.query." in k for k in target)
    q, k_, v, o = (
        ("attention.attention.query", "attention.attention.key", "attention.attention.value",
         "attention.output.dense")
        if old_layout else ("attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj")
    )  # fmt: skip
    out: dict[str, torch.Tensor] = {}
    simple = {
        "cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token",
        "pos_embed": "embeddings.position_embeddings",
        "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
        "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias",
    }  # fmt: skip
    for key, val in state.items():
        if key in simple:
            out[simple[key]] = val
            continue
        m = re.fullmatch(r"blocks\.(\d+)\.(.+)", key)
        if m is None:
            if key == "register_tokens":
                raise WeightsError("DINOv2 with registers: load it as a transformers folder instead")
            continue  # heads and other extras of a checkpoint
        n, rest = m.group(1), m.group(2)
        pre = f"encoder.layer.{n}."
        if rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]
            for name, part in zip((q, k_, v), val.chunk(3, dim=0), strict=True):
                out[f"{pre}{name}.{kind}"] = part
        elif rest.startswith("attn.proj."):
            out[f"{pre}{o}.{rest.rsplit('.', 1)[1]}"] = val
        elif rest in ("ls1.gamma", "ls2.gamma"):
            out[f"{pre}layer_scale{rest[2]}.lambda1"] = val
        else:  # norm1, norm2, mlp.fc1, mlp.fc2 keep their names
            out[pre + rest] = val
    if "embeddings.mask_token" in out and out["embeddings.mask_token"].ndim == 3:
        out["embeddings.mask_token"] = out["embeddings.mask_token"][0]
    return out


class DINOv2Embedder:
    """Averaged DINOv2 patch features of image crops, from a transformers folder or an original file."""

    def __init__(self, path, crop_size: int = 224):
        tf = _transformers()
        p = Path(path).expanduser()
        if p.is_dir():
            folder = _folder(p, "DINOv2")
            self.model = tf.Dinov2Model.from_pretrained(folder, local_files_only=True).eval()
        elif p.is_file():
            from dvmcli.weights import load_state_dict

            state = load_state_dict(p)
            if "cls_token" not in state or not any(k.startswith("blocks.") for k in state):
                raise WeightsError(f"{p}: not a facebookresearch DINOv2 state dict (no cls_token / blocks.N)")
            dim = int(state["cls_token"].shape[-1])
            depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
            patch = int(state["patch_embed.proj.weight"].shape[-1])
            grid = int(round(math.sqrt(state["pos_embed"].shape[1] - 1)))
            cfg = tf.Dinov2Config(
                hidden_size=dim, num_hidden_layers=depth, num_attention_heads=max(1, dim // 64),
                mlp_ratio=int(state["blocks.0.mlp.fc1.weight"].shape[0]) // dim, patch_size=patch,
                image_size=grid * patch, layerscale_value=1.0,
            )  # fmt: skip
            self.model = tf.Dinov2Model(cfg).eval()
            conv = convert_dinov2_state_dict(state, self.model.state_dict().keys())
            missing, unexpected = self.model.load_state_dict(conv, strict=False)
            if missing or unexpected:
                bad = f"missing {missing[:3]}, extra {unexpected[:3]}"
                raise WeightsError(f"{p}: DINOv2 weights do not fit ({bad})")
        else:
            raise InputError(f"DINOv2 model not found: {p}")
        patch = int(self.model.config.patch_size)
        self.crop_size = max(patch, crop_size // patch * patch)

    @torch.inference_mode()
    def __call__(self, crops: list[np.ndarray]) -> torch.Tensor:
        """``crops`` of ``(h, w, 3)`` uint8 RGB -> unit features ``(N, D)`` (mean of patch tokens)."""
        size = (self.crop_size, self.crop_size)
        x = torch.cat([
            F.interpolate(torch.from_numpy(np.ascontiguousarray(c)).permute(2, 0, 1)[None].float() / 255,
                          size=size, mode="bilinear", align_corners=False)
            for c in crops
        ])  # fmt: skip
        x = (x - torch.tensor(IMAGENET_MEAN)[:, None, None]) / torch.tensor(IMAGENET_STD)[:, None, None]
        tokens = self.model(pixel_values=x).last_hidden_state[:, 1:]
        return F.normalize(tokens.mean(1), dim=-1)


@DETECTORS.register("foundation", help="OWLv2 / GroundingDINO proposals re-ranked by DINOv2 (local files)")
class FoundationDetector:
    """The paper's detector on the user's local models (``--proposal-model``, ``--ranker-model``)."""

    name = "foundation"

    def __init__(self, proposals: str | None = None, ranker: str | None = None, ranking: str = "both",
                 max_proposals: int = 20, keep: int = 10, **_: object) -> None:  # fmt: skip
        if proposals is None:
            raise InputError(
                "detector 'foundation' needs --proposal-model FOLDER (OWLv2 or GroundingDINO, transformers)"
            )
        if ranking not in ("both", "prompt", "reference"):
            raise InputError(f"unknown ranking {ranking!r}; valid: both, prompt, reference")
        self.proposals = PromptProposals(proposals, max_proposals)
        self.embedder = DINOv2Embedder(ranker) if ranker is not None else None
        self.ranking, self.keep = ranking, int(keep)

    def __call__(self, image: np.ndarray, prompt: str | None = None, reference: np.ndarray | None = None,
                 box=None, reference_box=None) -> Detection:  # fmt: skip
        from dvmcli.crop import crop_square

        h, w = image.shape[:2]
        warnings: list[str] = []
        if not prompt:
            prompt = "object"
            warnings.append("no prompt: the proposal model was asked for 'object'")
        boxes, scores = self.proposals(image, prompt)
        if not len(boxes):
            warnings.append("the proposal model found no box: the whole image was used")
            return Detection((0.0, 0.0, float(w), float(h)), 0.0, None, "full-image", (), tuple(warnings))
        sims = None
        if self.embedder is not None and reference is not None:
            rh, rw = reference.shape[:2]
            rbox = reference_box if reference_box is not None else (0.0, 0.0, float(rw), float(rh))
            size = self.embedder.crop_size
            crops = [crop_square(reference, rbox, size)[0]] + [crop_square(image, b, size)[0] for b in boxes]
            feats = self.embedder(crops)
            sims = (feats[1:] @ feats[0]).double().numpy()
        elif self.ranking != "prompt":
            warnings.append("no DINOv2 model (--ranker-model) or no reference: ranked by the prompt alone")
        if sims is None or self.ranking == "prompt":
            order_key = scores
        elif self.ranking == "reference":
            order_key = sims
        else:
            order_key = sims + 0.5 * scores
        order = np.argsort(-order_key, kind="stable")
        props = tuple(
            {"xyxy": [float(v) for v in boxes[i]], "score": float(scores[i]),
             "similarity": None if sims is None else float(sims[i])}
            for i in order[: self.keep]
        )  # fmt: skip
        b = order[0]
        sim = None if sims is None else float(sims[b])
        xyxy = tuple(float(v) for v in boxes[b])
        return Detection(xyxy, float(scores[b]), sim, "detector", props, tuple(warnings))
