"""Batched image preprocessing driven by a model's own `preprocessor_config.json` (resize, center
crop, rescale, normalise), in torch on whole batches: no per-image Python loop in the hot path.

Images of one shape are processed as one tensor; a batch mixing shapes is split by shape first."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

_RESAMPLE = {0: "nearest", 2: "bilinear", 3: "bicubic"}  # PIL codes used in HF configs


@dataclass(frozen=True)
class Preprocessor:
    do_resize: bool
    shortest_edge: Optional[int]
    size_hw: Optional[tuple[int, int]]
    resample: str
    do_center_crop: bool
    crop_hw: Optional[tuple[int, int]]
    rescale: Optional[float]
    mean: Optional[tuple[float, float, float]]
    std: Optional[tuple[float, float, float]]

    @staticmethod
    def from_config(cfg: dict) -> "Preprocessor":
        size = cfg.get("size") or {}
        crop = cfg.get("crop_size") or {}
        if isinstance(size, int):
            size = {"shortest_edge": size}
        if isinstance(crop, int):
            crop = {"height": crop, "width": crop}
        return Preprocessor(
            do_resize=bool(cfg.get("do_resize", True)),
            shortest_edge=size.get("shortest_edge"),
            size_hw=(size["height"], size["width"]) if "height" in size else None,
            resample=_RESAMPLE.get(int(cfg.get("resample", 3)), "bicubic"),
            do_center_crop=bool(cfg.get("do_center_crop", False)),
            crop_hw=(crop["height"], crop["width"]) if "height" in crop else None,
            rescale=float(cfg.get("rescale_factor", 1 / 255)) if cfg.get("do_rescale", True) else None,
            mean=tuple(cfg["image_mean"]) if cfg.get("do_normalize", True) and "image_mean" in cfg else None,
            std=tuple(cfg["image_std"]) if cfg.get("do_normalize", True) and "image_std" in cfg else None,
        )

    @staticmethod
    def from_dir(model_dir: str | Path) -> "Preprocessor":
        return Preprocessor.from_config(json.loads((Path(model_dir) / "preprocessor_config.json").read_text()))

    def _resize_hw(self, h: int, w: int) -> tuple[int, int]:
        if self.size_hw:
            return self.size_hw
        if self.shortest_edge:
            s = self.shortest_edge
            return (s, int(s * w / h)) if h <= w else (int(s * h / w), s)
        return h, w

    def _group(self, batch):
        """uint8 [B, H, W, 3] (one shape) -> float32 [B, 3, h, w] model input."""
        import torch
        import torch.nn.functional as F

        # uint8 NCHW in channels-last memory: torch's fast uint8 antialiased resize path, and the
        # same quantisation as HF's processors (they resize uint8 images)
        x = torch.from_numpy(np.ascontiguousarray(batch)).permute(0, 3, 1, 2)
        if self.do_resize:
            h, w = self._resize_hw(x.shape[2], x.shape[3])
            if (h, w) != tuple(x.shape[2:]):
                kwargs = {"antialias": True} if self.resample in ("bilinear", "bicubic") else {}
                x = F.interpolate(
                    x, size=(h, w), mode=self.resample, align_corners=False if self.resample != "nearest" else None, **kwargs
                )
        if self.do_center_crop and self.crop_hw:  # crop the uint8 view first: convert only what is kept
            ch, cw = self.crop_hw
            top = max(0, (x.shape[2] - ch) // 2)
            left = max(0, (x.shape[3] - cw) // 2)
            x = x[:, :, top : top + ch, left : left + cw]
        x = x.float()
        # one fused pass in place: (x * rescale - mean) / std == x * (rescale / std) - mean / std
        scale = torch.full((1, 3, 1, 1), self.rescale if self.rescale is not None else 1.0)
        shift = torch.zeros((1, 3, 1, 1))
        if self.mean is not None and self.std is not None:
            std = torch.tensor(self.std).view(1, 3, 1, 1)
            scale = scale / std
            shift = torch.tensor(self.mean).view(1, 3, 1, 1) / std
        if self.rescale is not None or self.mean is not None:
            x.mul_(scale).sub_(shift)
        return x

    def __call__(self, images: Sequence[np.ndarray]):
        """A list of uint8 HxWx3 images (any mix of shapes) -> one float32 tensor [B, 3, h, w]."""
        import torch

        by_shape: dict[tuple, list[int]] = {}
        for i, img in enumerate(images):
            by_shape.setdefault(img.shape, []).append(i)
        if len(by_shape) == 1:
            return self._group(np.stack(images) if not isinstance(images, np.ndarray) else images)
        parts = []
        for idx in by_shape.values():
            t = self._group(np.stack([images[i] for i in idx]))
            parts.append((idx, t))
        first = parts[0][1]
        result = torch.empty((len(images), *first.shape[1:]), dtype=first.dtype)
        for idx, t in parts:
            result[idx] = t
        return result
