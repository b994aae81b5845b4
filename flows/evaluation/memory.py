"""The evaluation's memory: background Open-X fixtures by the build flow, the expert demos by the
append flow, reused when already under ROOT; and the runtime objects a grid searches with.

Few-shot: the demos' dataset is in the memory. Zero-shot: the same memory with every dataset
recorded in the sim scene (the reach demos, and the push episode `rtcache anchor` appends) excluded
from retrieval (no in-domain frames at all)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from catalog.settings import SIM_MODELS, model_dir_for
from catalog.versions import current_version
from flows.append_episodes import append_episodes_flow
from flows.build_memory import build_memory_flow
from flows.embed import embed_flow
from flows.evaluation.config import EvalConfig
from flows.index import index_flow
from schemas.errors import RTCacheError
from sim.conditions import few_shot_conditions
from sim.demos import DEMO_DATASET, write_demos
from sim.push import PUSH_DATASET
from transforms.encoders import pixels_side
from transforms.fixtures import DEFAULT_DATASETS, write_fixtures


def eval_model_dir(root: str, encoder: str, model_dir: Optional[str]) -> Optional[str]:
    """Real weights from --model-dir / $RTCACHE_MODEL_DIR / the directory ROOT remembers; else tiny
    random models written under ROOT/sim/models."""
    if pixels_side(encoder):
        return None
    given = model_dir_for(root, model_dir)
    if given:
        return given
    from transforms.encoders import write_tiny_models

    models = Path(root).joinpath(*SIM_MODELS)
    if not (models / ".complete").exists():
        write_tiny_models(str(models))
        (models / ".complete").write_text("tiny random models\n")
    return str(models)


def prepare_memory(
    root: str, encoder: str, model_dir: Optional[str], image_size: int = 128, background_episodes: int = 2
) -> dict[str, Any]:
    """Build what the evaluation needs under ROOT, reusing what is already there."""

    steps: list[str] = []
    sim = Path(root) / "sim"
    version = current_version(root)
    if version is None:
        background = sim / "background"
        write_fixtures(background, DEFAULT_DATASETS, episodes=background_episodes, seed=0, image_size=64)
        build_memory_flow(
            sources=[str(background / n) for n in DEFAULT_DATASETS],
            root=root,
            encoder=encoder,
            model_dir=model_dir,
            sample_size=500,
            publish=False,
        )
        steps.append("built background memory (Open-X fixtures)")
        version = current_version(root)
    if encoder not in version.artifacts.embeddings:
        embed_flow(encoder=encoder, model_dir=model_dir, root=root)
        index_flow(root=root, encoder=encoder, sample_size=500)
        steps.append(f"embedded and indexed the memory with {encoder}")
        version = current_version(root)
    if DEMO_DATASET not in version.datasets:
        src, spec = write_demos(sim / "demos", few_shot_conditions(), image_size)
        append_episodes_flow(source=str(src), specs=[str(spec)], root=root, model_dir=model_dir, publish=False)
        steps.append("recorded the expert demos and appended them")
        version = current_version(root)
    if version.datasets[DEMO_DATASET].frames == 0:
        raise RTCacheError(f"{root}: the memory holds no frames of {DEMO_DATASET}")
    return {"version": version.id, "steps": steps}


ZERO_SHOT_EXCLUDED = (DEMO_DATASET, PUSH_DATASET)  # every dataset recorded in the sim scene


def load_runtime(root: str, cfg: EvalConfig, version: Optional[str] = None):
    from runtime.factory import make_record_store
    from runtime.memory import Memory
    from transforms.encoders import load_encoder, resolve_encoder

    memory = Memory.open(root, cfg.encoder, version)
    if cfg.protocol == "zero-shot":
        memory.exclude_datasets(set(ZERO_SHOT_EXCLUDED))
    records = make_record_store(root, memory.version.id)
    encoder = load_encoder(resolve_encoder(cfg.encoder, cfg.model_dir), "cpu")
    return memory, records, encoder
