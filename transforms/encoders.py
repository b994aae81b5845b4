"""Frame encoders behind one small interface: `name`, `dim`, `weights_hash`, and
`embed(list of uint8 HxWx3) -> float32 [B, dim]`, L2-normalised.

Weights load with transformers from a local directory only (never the network): `--model-dir`
(or $RTCACHE_MODEL_DIR) holding `<model>/` or `<org>/<model>/`, else the local Hugging Face cache.
`rtcache models init-tiny` writes tiny randomly initialised models in the same layout, with the real
output dimensions, so tests and the offline demo run the same loading and forward code."""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from schemas.defaults import MODEL_DIR_ENV
from schemas.errors import RTCacheError
from schemas.names import check_name
from transforms.preprocess import Preprocessor


@dataclass(frozen=True)
class PartSpec:
    """One model of an encoder: where its weights live and which output is the image embedding."""

    repo: str  # Hugging Face repo id; its last component is the directory name under --model-dir
    model_class: str  # transformers class name
    pooled: str  # output attribute taken as the embedding
    dim_from: tuple[str, ...]  # config path of the embedding width

    @property
    def dirname(self) -> str:
        return self.repo.split("/")[-1]


# DINOv2 ViT-L/14: `pooler_output` is the CLS token after the final layernorm (1024-d).
# SigLIP so400m: the vision tower's `pooler_output`, its multi-head attention-pooling head (1152-d).
# CLIP: `image_embeds`, the pooled CLS token through the visual projection (projection_dim).
DINOV2 = PartSpec("facebook/dinov2-large", "Dinov2Model", "pooler_output", ("hidden_size",))
SIGLIP = PartSpec("google/siglip-so400m-patch14-384", "SiglipVisionModel", "pooler_output", ("hidden_size",))
CLIP_DEFAULT = PartSpec("openai/clip-vit-base-patch32", "CLIPVisionModelWithProjection", "image_embeds", ("projection_dim",))

ENCODER_PARTS: dict[str, tuple[PartSpec, ...]] = {
    "dinov2-siglip": (DINOV2, SIGLIP),  # the paper's key: e = Norm([d || s]), 2176-d
    "clip": (CLIP_DEFAULT,),  # the paper's ablation; `clip.<model name>` picks another CLIP model
}
OTHER_CLIP = "clip."  # `clip.<name>`: the CLIP vision model in <model dir>/<name> (or any org's in the HF cache)


PIXELS = "pixels"  # `pixels.<side>`: the same model-free key at side x side (PIXELS_SIDE by default)


def pixels_side(name: str) -> Optional[int]:
    """The side of a pixels key (`pixels` -> PIXELS_SIDE, `pixels.32` -> 32), None for a model's name."""
    if name == PIXELS:
        return PIXELS_SIDE
    side = name[len(PIXELS) + 1 :] if name.startswith(PIXELS + ".") else ""
    if side.isdigit() and 4 <= int(side) <= 128:
        return int(side)
    return None


def encoder_parts(name: str) -> tuple[PartSpec, ...]:
    """The models of an encoder. Encoder names are names (schemas/names.py): they name lake folders."""
    if pixels_side(name):
        return ()
    check_name("encoder", name)
    if name.startswith(OTHER_CLIP):  # the model's name is a name too: `clip..` must not reach the parent folder
        model = check_name("CLIP model (clip.<name>)", name[len(OTHER_CLIP) :])
        return (PartSpec(model, CLIP_DEFAULT.model_class, CLIP_DEFAULT.pooled, CLIP_DEFAULT.dim_from),)
    if name not in ENCODER_PARTS:
        raise RTCacheError(
            f"unknown encoder {name!r} (known: {', '.join(ENCODER_PARTS)}, pixels, pixels.<side>, {OTHER_CLIP}<model name>)"
        )
    return ENCODER_PARTS[name]


def default_model_dir() -> Optional[str]:
    return os.environ.get(MODEL_DIR_ENV)


def _hf_cache_base() -> Path:
    return Path(os.environ.get("HF_HUB_CACHE") or Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub")


def _hf_cache_dirs(repo: str) -> list[Path]:
    """Snapshots of a repo in the local Hugging Face cache; a bare model name matches any org's."""
    base = _hf_cache_base()
    pattern = f"models--{repo.replace('/', '--')}" if "/" in repo else f"models--*--{repo}"
    return sorted(snap for d in sorted(base.glob(pattern)) if (d / "snapshots").is_dir() for snap in (d / "snapshots").iterdir())


def locate_part(part: PartSpec, model_dir: Optional[str]) -> Path:
    """The local directory holding this part's weights; a clear one-line error when there is none."""
    looked: list[str] = []
    if model_dir:
        for cand in (Path(model_dir) / part.dirname, Path(model_dir) / part.repo):
            looked.append(str(cand))
            if (cand / "config.json").is_file():
                return cand
    for cand in _hf_cache_dirs(part.repo):
        if (cand / "config.json").is_file():
            return cand
    looked.append(f"the Hugging Face cache {_hf_cache_base()} for {part.repo}")
    raise RTCacheError(
        f"model weights for {part.repo} not found (looked in {', '.join(looked)}); put the downloaded model "
        f"directory there (--model-dir or RTCACHE_MODEL_DIR), or run `rtcache models init-tiny --out DIR` for tiny random test models"
    )


def _weights_hash(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(path.iterdir()):
        if file.name == "config.json" or file.suffix in (".safetensors", ".bin"):
            digest.update(file.name.encode())
            with open(file, "rb") as handle:
                for chunk in iter(lambda: handle.read(1 << 22), b""):
                    digest.update(chunk)
    return digest.hexdigest()


def _config_dim(path: Path, dim_from: tuple[str, ...]) -> int:
    cfg = json.loads((path / "config.json").read_text())
    if "vision_config" in cfg and dim_from[0] not in cfg:
        cfg = cfg["vision_config"]
    value = cfg
    for k in dim_from:
        value = value[k]
    return int(value)


@dataclass(frozen=True)
class EncoderInfo:
    """What is known of an encoder before loading any weights (so a pipeline can refuse early)."""

    name: str
    dim: int
    weights_hash: str
    part_dirs: tuple[str, ...]
    tiny: bool

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "dim": self.dim,
            "weights_hash": self.weights_hash,
            "part_dirs": list(self.part_dirs),
            "tiny": self.tiny,
        }


def resolve_encoder(name: str, model_dir: Optional[str] = None) -> EncoderInfo:
    """Find every part's weights locally, hash them and read the output width from the configs."""
    side = pixels_side(name)
    if side:
        return EncoderInfo(name, side * side * 3, "pixels-v1" if side == PIXELS_SIDE else f"pixels-v1-{side}", (), False)
    parts = encoder_parts(name)
    dirs = [locate_part(p, model_dir or default_model_dir()) for p in parts]
    dim = sum(_config_dim(d, p.dim_from) for d, p in zip(dirs, parts))
    weights_hash = hashlib.sha256("|".join(_weights_hash(d) for d in dirs).encode()).hexdigest()
    tiny = all((d / "RTCACHE_TINY").exists() for d in dirs)
    return EncoderInfo(name, dim, weights_hash, tuple(str(d) for d in dirs), tiny)


def pick_device(device: str = "auto") -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


class _Part:
    def __init__(self, spec: PartSpec, path: str, device: str):
        import torch
        import transformers

        cls = getattr(transformers, spec.model_class)
        self.dtype = torch.float16 if device.startswith("cuda") else torch.float32
        self.model = cls.from_pretrained(path, local_files_only=True, dtype=self.dtype).to(device).eval()
        self.pre = Preprocessor.from_dir(path)
        self.pooled = spec.pooled
        self.device = device

    def prepare(self, images):
        """uint8 images (a list, or one [B, H, W, 3] array) -> the model's input tensor on its device."""
        import torch

        with torch.inference_mode():
            return self.pre(images).to(self.device, self.dtype)

    def forward(self, pixels) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return getattr(self.model(pixel_values=pixels), self.pooled).float().cpu().numpy()

    def __call__(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return self.forward(self.prepare(images))


PIXELS_SIDE = 16


class Encoder:
    """L2-normalised concatenation of each part's pooled embedding: e = Norm([p1 || p2 || ...])."""

    def __init__(self, info: EncoderInfo, device: str = "auto"):
        self.info = info
        self.name = info.name
        self.dim = info.dim
        self.weights_hash = info.weights_hash
        self.device = pick_device(device)
        self.pixels_side = pixels_side(info.name)
        parts = () if self.pixels_side else encoder_parts(info.name)
        self._parts = [_Part(spec, path, self.device) for spec, path in zip(parts, info.part_dirs)]

    def forward_preprocessed(self, pixel_batches):
        """The bare model forward pass (for benchmarks): preprocessed tensors in, raw pooled out."""
        import torch

        with torch.inference_mode():
            return [getattr(p.model(pixel_values=x), p.pooled) for p, x in zip(self._parts, pixel_batches)]

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        if len(images) == 0:
            return np.zeros((0, self.dim), np.float32)
        if self.pixels_side:
            return pixel_embed(images, self.pixels_side)
        # one stacked uint8 batch shared by every part (each part's preprocessing reads it)
        shapes = {img.shape for img in images}
        batch = np.stack(images) if len(shapes) == 1 and not isinstance(images, np.ndarray) else images
        joined = np.concatenate([part(batch) for part in self._parts], axis=1).astype(np.float32)
        return joined / np.maximum(np.linalg.norm(joined, axis=1, keepdims=True), 1e-12)


def pixel_embed(images: Sequence[np.ndarray], side: int = PIXELS_SIDE) -> np.ndarray:
    """Offline reference key: each image area-averaged to side x side RGB, centred, L2-normalised."""
    import torch.nn.functional as F

    pre = Preprocessor(True, None, (side, side), "bilinear", False, None, 1 / 255, None, None)
    x = pre(images)
    x = F.adaptive_avg_pool2d(x, side) if x.shape[-1] != side else x
    flat = x.reshape(len(images), -1).numpy().astype(np.float32)
    flat -= flat.mean(axis=1, keepdims=True)
    return flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)


# --- tiny random models ------------------------------------------------------------------------------

TINY_IMAGE = 56


def write_tiny_models(out: str | Path, seed: int = 0) -> dict[str, str]:
    """Tiny randomly initialised DINOv2, SigLIP and CLIP models from transformers configs, with the
    real embedding widths (1024, 1152, 512) but one layer and 56 px inputs, in the --model-dir layout."""
    import transformers

    specs = [
        (
            DINOV2,
            transformers.Dinov2Config(
                hidden_size=1024, num_hidden_layers=1, num_attention_heads=4, mlp_ratio=1, patch_size=14, image_size=TINY_IMAGE
            ),
            {
                "image_processor_type": "BitImageProcessor",
                "do_resize": True,
                "size": {"shortest_edge": 64},
                "resample": 3,
                "do_center_crop": True,
                "crop_size": {"height": TINY_IMAGE, "width": TINY_IMAGE},
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.485, 0.456, 0.406],
                "image_std": [0.229, 0.224, 0.225],
                "do_convert_rgb": True,
            },
        ),
        (
            SIGLIP,
            transformers.SiglipVisionConfig(
                hidden_size=1152,
                intermediate_size=256,
                num_hidden_layers=1,
                num_attention_heads=4,
                patch_size=14,
                image_size=TINY_IMAGE,
            ),
            {
                "image_processor_type": "SiglipImageProcessor",
                "do_resize": True,
                "size": {"height": TINY_IMAGE, "width": TINY_IMAGE},
                "resample": 3,
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.5, 0.5, 0.5],
                "image_std": [0.5, 0.5, 0.5],
                "do_convert_rgb": True,
            },
        ),
        (
            CLIP_DEFAULT,
            transformers.CLIPVisionConfig(
                hidden_size=64,
                intermediate_size=128,
                num_hidden_layers=1,
                num_attention_heads=2,
                patch_size=14,
                image_size=TINY_IMAGE,
                projection_dim=512,
            ),
            {
                "image_processor_type": "CLIPImageProcessor",
                "do_resize": True,
                "size": {"shortest_edge": TINY_IMAGE},
                "resample": 3,
                "do_center_crop": True,
                "crop_size": {"height": TINY_IMAGE, "width": TINY_IMAGE},
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.48145466, 0.4578275, 0.40821073],
                "image_std": [0.26862954, 0.26130258, 0.27577711],
                "do_convert_rgb": True,
            },
        ),
    ]
    return write_random_models(out, specs, seed, tiny_marker=True)


def write_full_size_random_models(out: str | Path) -> dict[str, str]:
    """DINOv2 ViT-L/14 and SigLIP so400m/14-384 with their published configs and image processors,
    randomly initialised (no hub here): the forward pass costs what the real one costs."""
    import transformers

    specs = [
        (
            DINOV2,
            transformers.Dinov2Config(
                hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4, patch_size=14, image_size=518
            ),
            {
                "image_processor_type": "BitImageProcessor",
                "do_resize": True,
                "size": {"shortest_edge": 256},
                "resample": 3,
                "do_center_crop": True,
                "crop_size": {"height": 224, "width": 224},
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.485, 0.456, 0.406],
                "image_std": [0.229, 0.224, 0.225],
            },
        ),
        (
            SIGLIP,
            transformers.SiglipVisionConfig(
                hidden_size=1152,
                intermediate_size=4304,
                num_hidden_layers=27,
                num_attention_heads=16,
                patch_size=14,
                image_size=384,
            ),
            {
                "image_processor_type": "SiglipImageProcessor",
                "do_resize": True,
                "size": {"height": 384, "width": 384},
                "resample": 3,
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": [0.5, 0.5, 0.5],
                "image_std": [0.5, 0.5, 0.5],
            },
        ),
    ]
    return write_random_models(out, specs)


def write_random_models(out: str | Path, specs, seed: int = 0, tiny_marker: bool = False) -> dict[str, str]:
    """Randomly initialise each (PartSpec, transformers config, preprocessor config) and save it in
    the --model-dir layout; `tiny_marker` flags the directories as test models (EncoderInfo.tiny)."""
    import torch
    import transformers

    written = {}
    for spec, config, pre in specs:
        torch.manual_seed(seed)
        model_dir = Path(out) / spec.dirname
        getattr(transformers, spec.model_class)(config).save_pretrained(model_dir)
        (model_dir / "preprocessor_config.json").write_text(json.dumps(pre, indent=1))
        if tiny_marker:
            (model_dir / "RTCACHE_TINY").write_text(
                "Randomly initialised by `rtcache models init-tiny`: a weak key, for tests only.\n"
            )
        written[spec.repo] = str(model_dir)
    return written


_LOADED: dict[tuple[str, str, str], Encoder] = {}
_LOAD_LOCK = threading.Lock()


def load_encoder(info: EncoderInfo, device: str = "auto") -> Encoder:
    """The encoder for these weights, loaded once per worker process (kept across bundles and
    pipelines: weights are immutable, keyed by their hash)."""
    key = (info.name, info.weights_hash, device)
    with _LOAD_LOCK:
        if key not in _LOADED:
            _LOADED[key] = Encoder(info, device)
        return _LOADED[key]
