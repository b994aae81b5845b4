"""The evaluation flow: prepare the memory (build + append of the expert demos, reused when present),
run the simulated grid, and publish the report as Prefect artifacts."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE

from flows.evaluation.config import EvalConfig
from flows.evaluation.grid import evaluate
from schemas import defaults
from schemas.defaults import DEFAULT_ENCODER


@task(name="evaluate-grid", cache_policy=NO_CACHE)
def evaluate_task(root: str, cfg: EvalConfig, out: Optional[str]) -> dict[str, Any]:
    return evaluate(root, cfg, out)


@flow(name="evaluate")
def evaluate_flow(
    root: str = ".rtcache",
    out: Optional[str] = None,
    protocol: str = "few-shot",
    views: list[str] = ("wrist", "side", "front"),
    objects: list[str] = ("bottle", "mug", "bowl"),
    trials: int = 3,
    controllers: list[str] = ("rtcache", "vinn"),
    horizons: list[int] = (1, 3, 5),
    seed: int = 0,
    encoder: str = DEFAULT_ENCODER,
    model_dir: Optional[str] = None,
    mode: str = defaults.SEARCH_MODE,
    m: int = defaults.SEARCH_M,
    k: int = defaults.CONTROL_K,
    vinn_k: int = defaults.VINN_K,
    choice: str = defaults.DEFAULT_CHOICE,
    image_size: int = 128,
    router: str = defaults.DEFAULT_ROUTER,
    key: str = defaults.DEFAULT_KEY,
    state_weight: float = defaults.STATE_WEIGHT,
    server: Optional[str] = None,
    fallback: str = "none",
    min_confidence: float = defaults.MIN_CONFIDENCE,
) -> dict[str, Any]:
    """RT-Cache vs VINN on the simulated Panda: the JSON document of `rtcache eval --json`."""
    cfg = EvalConfig(
        protocol=protocol,
        views=list(views),
        objects=list(objects),
        trials=trials,
        controllers=list(controllers),
        horizons=[int(h) for h in horizons],
        seed=seed,
        encoder=encoder,
        model_dir=model_dir,
        mode=mode,
        m=m,
        k=k,
        vinn_k=vinn_k,
        choice=choice,
        router=router,
        image_size=image_size,
        key=key,
        state_weight=state_weight,
        server=server,
        fallback=fallback,
        min_confidence=min_confidence,
    )
    doc = evaluate_task(root, cfg, out)
    table = [{name: (str(v) if isinstance(v, (dict, list)) else v) for name, v in r.items()} for r in doc["rows"]]
    create_table_artifact(table, key="rtcache-eval-rows", description=f"{protocol} evaluation, encoder {encoder}")
    markdown = Path(doc["report"]["report"]).read_text() if doc.get("report") else f"rows: {len(doc['rows'])}"
    create_markdown_artifact(markdown, key="rtcache-eval-report", description=f"{protocol} evaluation report")
    return doc
