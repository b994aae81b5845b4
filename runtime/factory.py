"""One way to make each runtime object the CLI, the sim and the evaluation use: a controller from a
`ControllerSpec`, a record store from where the step records live (the lake, or MongoDB)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

from runtime.control import RTCacheController, VINNController
from runtime.memory import Memory
from runtime.records import LakeRecordStore, MongoRecordStore, RecordStore
from runtime.search import SearchParams
from schemas import defaults
from schemas.errors import check_choice
from warehouse.mongo import DEFAULT_COLLECTION, DEFAULT_DB

CONTROLLERS = ("rtcache", "vinn")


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


def make_controller(spec: ControllerSpec, memory: Memory, records: RecordStore, encoder):
    """An RT-Cache or VINN controller over this memory; `encoder` is the loaded model (embed())."""
    check_choice("controller", spec.kind, CONTROLLERS)
    if spec.kind == "rtcache":
        params = replace(spec.search, n=spec.horizon, camera=spec.view)
        return RTCacheController(memory, records, encoder, params, spec.state_dataset)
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
