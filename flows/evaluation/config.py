"""What an evaluation runs: protocol, views, objects, trials, controllers, horizons, key and search
parameters, in one dataclass that the CLI, the Prefect flow and the JSON report share."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

from runtime.confidence import MIN_CONFIDENCE, check_fallback
from runtime.factory import CONTROLLERS, ControllerSpec
from runtime.search import SearchParams
from schemas import defaults
from schemas.defaults import BR_HORIZON
from schemas.errors import RTCacheError, check_choice
from sim.demos import DEMO_DATASET
from sim.scene import HAND_VIEWS, OBJECTS, VIEWS

# few-shot: the demos in the memory, test placements uniform over the table (harder than the paper);
# paper: the paper's own test, objects re-set by hand at the demos' spots (a few cm off, any yaw);
# zero-shot: uniform placements with every sim-recorded dataset excluded from retrieval
PROTOCOLS = ("few-shot", "paper", "zero-shot")
PLACEMENTS = {"few-shot": "uniform", "paper": "demo_spots", "zero-shot": "uniform"}
OUTCOMES = ("success", "near_miss", "wrong_turn", "out_of_workspace", "abstained")


@dataclass
class EvalConfig:
    protocol: str = "few-shot"
    views: Sequence[str] = VIEWS
    objects: Sequence[str] = OBJECTS
    trials: int = 3
    controllers: Sequence[str] = CONTROLLERS
    horizons: Sequence[int] = (1, 3, 5)
    seed: int = 0
    encoder: str = defaults.DEFAULT_ENCODER
    model_dir: Optional[str] = None
    mode: str = defaults.SEARCH_MODE
    m: int = defaults.SEARCH_M
    k: int = defaults.CONTROL_K
    vinn_k: int = defaults.VINN_K
    choice: str = defaults.DEFAULT_CHOICE
    router: str = defaults.DEFAULT_ROUTER
    image_size: int = 128
    key: str = defaults.DEFAULT_KEY
    state_weight: float = defaults.STATE_WEIGHT
    server: Optional[str] = None  # decide through `rtcache serve` at this URL (the memory is the server's)
    fallback: str = "none"  # RT-Cache below the confidence threshold: none|hold|vinn|stop (runtime/confidence.py)
    min_confidence: float = MIN_CONFIDENCE

    @property
    def placement(self) -> str:
        return PLACEMENTS[self.protocol]

    @property
    def with_demos(self) -> bool:
        """Whether the demos are retrievable (VINN and the nearest-demo ceiling need them)."""
        return self.protocol != "zero-shot"

    def controller_spec(self, kind: str, view: str, horizon: int = 1) -> ControllerSpec:
        """The runtime factory's spec of one of this grid's controllers."""
        search = SearchParams(
            k=self.k,
            m=self.m,
            mode=self.mode,
            choice=self.choice,
            router=self.router,
            key=self.key,
            state_weight=self.state_weight,
            min_confidence=self.min_confidence,
        )
        return ControllerSpec(
            kind, view, horizon, search, self.vinn_k, DEMO_DATASET, state_dataset=DEMO_DATASET, fallback=self.fallback
        )

    def check(self) -> None:
        check_choice("protocol", self.protocol, PROTOCOLS)
        for view in self.views:
            check_choice("view", view, VIEWS)
        if self.protocol == "zero-shot" and any(view in HAND_VIEWS for view in self.views):
            raise RTCacheError(
                f"--protocol zero-shot: no memory frames of the hand views ({', '.join(HAND_VIEWS)}) but the sim's demos"
            )
        for obj in self.objects:
            check_choice("object", obj, OBJECTS)
        for controller in self.controllers:
            check_choice("controller", controller, CONTROLLERS)
        check_choice("router", self.router, defaults.ROUTERS)
        check_choice("mode", self.mode, defaults.MODES)
        check_choice("choice", self.choice, defaults.CHOICES)
        check_choice("key", self.key, defaults.KEYS)
        if self.state_weight < 0:
            raise RTCacheError("--state-weight must be at least 0")
        check_fallback(self.fallback, self.min_confidence)
        if self.protocol == "zero-shot" and "br" in self.controllers and len(self.controllers) == 1:
            raise RTCacheError("--protocol zero-shot hides the demos that BR clones: nothing to run")
        if self.server and "br" in self.controllers:
            raise RTCacheError("--controllers br runs in-process: its policy is trained and kept under ROOT (drop --server)")
        if "br" in self.controllers and any(h > BR_HORIZON for h in self.horizons):
            raise RTCacheError(f"the BR policy predicts {BR_HORIZON} translations a decision: horizons 1 to {BR_HORIZON}")
        if self.protocol == "zero-shot" and self.fallback == "vinn":
            raise RTCacheError("--protocol zero-shot hides the demos that --fallback vinn would average: use hold or stop")
        if self.trials < 1 or any(h < 1 for h in self.horizons):
            raise RTCacheError("--trials and every horizon must be at least 1")
