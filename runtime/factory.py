"""One way to make each runtime object the CLI, the sim and the evaluation use: a controller from a
`ControllerSpec`, a record store from where the step records live (the lake, or MongoDB)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

from runtime.behavior import BCPolicy, BRController
from runtime.control import RTCacheController, VINNController
from runtime.memory import Memory
from runtime.records import LakeRecordStore, MongoRecordStore, RecordStore
from runtime.search import SearchParams
from schemas import defaults
from schemas.errors import check_choice
from warehouse.mongo import DEFAULT_COLLECTION, DEFAULT_DB

CONTROLLERS = ("rtcache", "vinn", "br")  # br: Behavior Retrieval, a BC policy trained on demos + retrieved prior data


@dataclass(frozen=True)
class ControllerSpec:
    """Which controller, for which camera view; `search` gives k, m, mode, choice and router (its n
    and camera are the horizon and the view). VINN averages `vinn_k` frames of `demo_dataset`."""

    kind: str
    view: str
    horizon: int = 3
    search: SearchParams = field(default_factory=lambda: SearchParams(k=defaults.CONTROL_K))
    vinn_k: int = defaults.VINN_K
    demo_dataset: Optional[str] = None
    state_dataset: Optional[str] = None  # image+state: the dataset whose frame the robot's positions are in
    fallback: str = "none"  # RT-Cache below the confidence threshold (search.min_confidence): none|hold|vinn|stop
    policy: Optional[str] = None  # br: the trained policy file (flows/evaluation/behavior.py writes it under ROOT)


def make_controller(spec: ControllerSpec, memory: Memory, records: RecordStore, encoder):
    """An RT-Cache, VINN or BR controller over this memory; `encoder` is the loaded model (embed())."""
    check_choice("controller", spec.kind, CONTROLLERS)
    if spec.kind == "rtcache":
        params = replace(spec.search, n=spec.horizon, camera=spec.view)
        vinn = None
        if spec.fallback == "vinn":
            if spec.demo_dataset is None:
                raise ValueError("--fallback vinn needs the VINN controller's demo_dataset")
            vinn = VINNController(memory, encoder, spec.view, spec.demo_dataset, spec.vinn_k)
        return RTCacheController(memory, records, encoder, params, spec.state_dataset, spec.fallback, vinn)
    if spec.kind == "br":
        if spec.policy is None:
            raise ValueError("a BR controller needs its trained policy file")
        return BRController(BCPolicy.load(spec.policy), encoder, spec.horizon)
    if spec.demo_dataset is None:
        raise ValueError("a VINN controller needs its in-domain demo_dataset")
    return VINNController(memory, encoder, spec.view, spec.demo_dataset, spec.vinn_k)


def make_record_store(
    root: str, version: Optional[str], mongo_uri=None, database: str = DEFAULT_DB, collection: str = DEFAULT_COLLECTION
) -> RecordStore:
    """Step records from MongoDB when `mongo_uri` is given (a string or SecretStr), else from the lake."""
    if mongo_uri:
        from warehouse.mongo import MongoStore

        return MongoRecordStore(MongoStore(mongo_uri, database, collection))
    return LakeRecordStore(root, version)
