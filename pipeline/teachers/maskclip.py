"""The ``maskclip`` teacher: MaskCLIP dense features of an OpenAI CLIP ViT (default ViT-B/16) via open_clip.

MaskCLIP (Zhou et al., ECCV 2022) reads dense features from the last transformer block's *value* path: the
query-key attention of the last block is dropped, so every patch token keeps its own value vector.
For the tokens ``x`` entering the last block (after the first ``layers - 1`` blocks):

    v   = W_v LN_1(x) + b_v                       (value projection, third chunk of in_proj)
    y   = x + W_o v + b_o                         (out-projection + residual)
    y   = y + MLP(LN_2(y))                        (the block's MLP, residual)
    f   = normalize(LN_post(y) @ proj)            (per patch token, dropped class token)   -> (h, w, L)

The positional embeddings (trained at 224 x 224, a 14 x 14 grid) are bicubically interpolated to the input's
patch grid ``(H / 16, W / 16)``. Optional sliding windows (``window``, ``window_stride`` in input pixels) run the
model on crops and average the overlapping maps (each crop gets its own interpolated positions).
Text goes through CLIP's text tower; prompts are averaged over the 85 ``clip`` templates.

Weights: ``checkpoint`` = a local file (the OpenAI ``ViT-B-16.pt`` TorchScript archive, an open_clip
``.bin``/``.pt``/``.safetensors`` state dict) or an open_clip pretrained tag (e.g. ``openai``) where the machine can
download. ``checkpoint=None`` keeps random weights, for tests only (recorded as such in the teacher id).
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import asdict, dataclass
from typing import Any, Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from langocc.errors import DataError
from langocc.pipeline.teachers.base import Teacher, TeacherView
from langocc.vocabulary import load_templates

log = logging.getLogger(__name__)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass
class MaskCLIPConfig:
    """Options of the MaskCLIP teacher."""

    model_name: str = "ViT-B-16"
    """open_clip architecture name."""
    checkpoint: Optional[str] = None
    """Local weights file or open_clip pretrained tag; None = random weights (tests only)."""
    input_size: tuple[int, int] = (416, 736)
    """(H, W) each image is resized to before the forward pass (multiples of the patch size). 416 x 736 (a 26 x 46
    map, 16:9) is the largest such size whose int8 map stays within 1/4 of the bytes of fp16 features stored at the
    ray pixels at nuScenes LiDAR density (~15k rays per keyframe; docs/features.md)."""
    window: Optional[int] = None
    """Sliding-window crop size in input pixels (square); None = whole image at once."""
    window_stride: Optional[int] = None
    """Sliding-window step in input pixels (default: window // 2)."""
    device: str = "cpu"
    """torch device."""
    seed: int = 0
    """Seed of the random weights when checkpoint is None."""


def _file_sha256(path: str, limit: int = 1 << 24) -> str:
    """sha256 of the first 16 MiB + size of a file (fast fingerprint of a weights file)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read(limit))
    h.update(str(os.path.getsize(path)).encode())
    return h.hexdigest()[:12]


def interpolate_pos_embed(pos_embed: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """Bicubic resize of a ViT positional embedding ``(1 + g*g, C)`` to ``(1 + h*w, C)`` (class token kept)."""
    cls_pos, patch_pos = pos_embed[:1], pos_embed[1:]
    g = int(round(math.sqrt(patch_pos.shape[0])))
    assert g * g == patch_pos.shape[0], f"non-square positional grid {tuple(pos_embed.shape)}"
    if (g, g) == tuple(grid_hw):
        return pos_embed
    grid = patch_pos.reshape(1, g, g, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid.float(), size=tuple(grid_hw), mode="bicubic", align_corners=False)
    return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(-1, pos_embed.shape[1]).to(pos_embed.dtype)], 0)


def _load_state_dict(path: str) -> dict:
    """State dict of a local checkpoint: TorchScript archive (OpenAI) or a plain / wrapped state dict."""
    try:
        sd = torch.jit.load(path, map_location="cpu").state_dict()
    except (RuntimeError, ValueError):
        from open_clip.factory import load_state_dict

        sd = load_state_dict(path)
    for k in ("input_resolution", "context_length", "vocab_size"):
        sd.pop(k, None)
    return sd


def load_clip(cfg: MaskCLIPConfig):
    """(open_clip CLIP model in eval mode, weights tag). Raises DataError if the checkpoint does not fit."""
    import open_clip

    if cfg.checkpoint is not None and not os.path.isfile(cfg.checkpoint):
        # an open_clip pretrained tag (needs network access)
        model = open_clip.create_model(cfg.model_name, pretrained=cfg.checkpoint)
        tag = f"tag-{cfg.checkpoint}"
    else:
        sd = None
        if cfg.checkpoint is not None:  # read the file first: a broken file fails before building the model
            try:
                sd = _load_state_dict(cfg.checkpoint)
            except Exception as exc:  # noqa: BLE001 - any unreadable file is a data error
                raise DataError(f"{cfg.checkpoint}: not a readable checkpoint ({type(exc).__name__}: {exc})"[:300]) \
                    from exc
        torch.manual_seed(cfg.seed)
        model = open_clip.create_model(cfg.model_name, pretrained=None)
        if cfg.checkpoint is None:
            tag = f"random-seed{cfg.seed}"
            log.warning("maskclip teacher with RANDOM weights (no --checkpoint): features carry no meaning")
        else:
            try:
                result = model.load_state_dict(sd, strict=False)
            except RuntimeError as exc:  # shape mismatches
                first = str(exc).split("\n\t")[1] if "\n\t" in str(exc) else str(exc)
                raise DataError(f"{cfg.checkpoint}: does not fit {cfg.model_name} ({first.strip()[:200]})") from None
            if result.missing_keys or result.unexpected_keys:
                raise DataError(
                    f"{cfg.checkpoint}: does not fit {cfg.model_name} ({len(result.missing_keys)} missing keys, e.g. "
                    f"{result.missing_keys[:2]}; {len(result.unexpected_keys)} unexpected, e.g. "
                    f"{result.unexpected_keys[:2]})")
            tag = f"sha-{_file_sha256(cfg.checkpoint)}"
    return model.eval().to(cfg.device), tag


@torch.no_grad()
def maskclip_dense(visual, images: torch.Tensor) -> torch.Tensor:
    """MaskCLIP dense features (formula in the module docstring).

    Args:
        visual: open_clip ``VisionTransformer`` (``model.visual``).
        images: (B, 3, H, W) float, CLIP-normalised; H, W multiples of the patch size.
    Returns:
        (B, h, w, L) float32 L2-normalised features, h = H / patch, w = W / patch.
    """
    B, _, H, W = images.shape
    ph, pw = visual.patch_size
    assert H % ph == 0 and W % pw == 0, f"input {H}x{W} is not a multiple of the patch size {ph}x{pw}"
    h, w = H // ph, W // pw
    x = visual.conv1(images.to(visual.conv1.weight.dtype))  # (B, C, h, w)
    x = x.reshape(B, x.shape[1], h * w).permute(0, 2, 1)  # (B, hw, C)
    cls = visual.class_embedding.to(x.dtype).expand(B, 1, -1)
    x = torch.cat([cls, x], 1) + interpolate_pos_embed(visual.positional_embedding, (h, w)).to(x.dtype)
    x = visual.ln_pre(x)
    blocks = visual.transformer.resblocks
    for blk in blocks[:-1]:
        x = blk(x)
    last = blocks[-1]
    C = x.shape[-1]
    w_v = last.attn.in_proj_weight[2 * C:]
    b_v = last.attn.in_proj_bias[2 * C:]
    v = F.linear(last.ln_1(x), w_v, b_v)
    y = x + last.ls_1(last.attn.out_proj(v))
    y = y + last.ls_2(last.mlp(last.ln_2(y)))
    y = visual.ln_post(y[:, 1:])
    f = y @ visual.proj
    return F.normalize(f.float(), dim=-1).reshape(B, h, w, -1)


def window_origins(size: int, window: int, stride: int) -> list[int]:
    """Top-left offsets of sliding windows covering [0, size) (last window flush with the end)."""
    if window >= size:
        return [0]
    starts = list(range(0, size - window + 1, stride))
    if starts[-1] != size - window:
        starts.append(size - window)
    return starts


class MaskCLIPTeacher(Teacher):
    """MaskCLIP on an open_clip CLIP ViT (see module docstring)."""

    name = "maskclip"
    IMPL_VERSION = "1"

    def __init__(self, config: Optional[MaskCLIPConfig] = None):
        self.config = cfg = config or MaskCLIPConfig()
        import open_clip

        self.model, self._weights_tag = load_clip(cfg)
        self._tokenizer = open_clip.get_tokenizer(cfg.model_name)
        self._patch = tuple(self.model.visual.patch_size)
        H, W = cfg.input_size
        if H % self._patch[0] or W % self._patch[1]:
            raise ValueError(f"maskclip input_size {H}x{W} must be a multiple of the patch size {self._patch}")
        if cfg.window is not None and cfg.window % self._patch[0]:
            raise ValueError(f"maskclip window {cfg.window} must be a multiple of the patch size")
        self._dim = int(self.model.visual.output_dim)
        self._templates = load_templates("clip")
        self._mean = np.array(CLIP_MEAN, np.float32) * 255
        self._std = np.array(CLIP_STD, np.float32) * 255

    @property
    def teacher_id(self) -> str:
        return f"maskclip:{self.config.model_name}:{self._weights_tag}"

    @property
    def version(self) -> str:
        c = self.config
        win = f":win{c.window}-{c.window_stride or (c.window // 2)}" if c.window else ""
        return f"{self.IMPL_VERSION}:{c.input_size[0]}x{c.input_size[1]}{win}"

    @property
    def feature_dim(self) -> int:
        return self._dim

    @property
    def templates(self) -> list[str]:
        return list(self._templates)

    def config_dict(self) -> dict:
        d = asdict(self.config)
        d["input_size"] = list(d["input_size"])
        return {"teacher": self.name, **d}

    def map_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        H, W = self.config.input_size
        return H // self._patch[0], W // self._patch[1]

    def prepare(self, view: TeacherView) -> Any:
        """Resize (area) to input_size and CLIP-normalise: (3, H, W) float32 array."""
        H, W = self.config.input_size
        img = view.image
        if img.shape[:2] != (H, W):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        x = (img.astype(np.float32) - self._mean) / self._std
        return np.ascontiguousarray(x.transpose(2, 0, 1))

    @torch.no_grad()
    def forward(self, prepared: Sequence[Any]) -> np.ndarray:
        x = torch.from_numpy(np.stack(prepared, 0)).to(self.config.device)
        c = self.config
        if not c.window:
            return maskclip_dense(self.model.visual, x).cpu().numpy()
        B, _, H, W = x.shape
        ph, pw = self._patch
        stride = c.window_stride or c.window // 2
        out = torch.zeros(B, H // ph, W // pw, self._dim)
        count = torch.zeros(1, H // ph, W // pw, 1)
        for top in window_origins(H, c.window, stride):
            for left in window_origins(W, c.window, stride):
                crop = x[:, :, top:top + c.window, left:left + c.window]
                f = maskclip_dense(self.model.visual, crop).cpu()
                i0, j0 = top // ph, left // pw
                out[:, i0:i0 + f.shape[1], j0:j0 + f.shape[2]] += f
                count[:, i0:i0 + f.shape[1], j0:j0 + f.shape[2]] += 1
        return F.normalize(out / count, dim=-1).numpy()

    @torch.no_grad()
    def encode_text_raw(self, texts: Sequence[str]) -> np.ndarray:
        tokens = self._tokenizer(list(texts)).to(self.config.device)
        emb = self.model.encode_text(tokens)
        return F.normalize(emb.float(), dim=-1).cpu().numpy()
