"""Every default a user can override, in one place: the encoder, where model weights come from, and
the search parameters. The CLI's options, the flows' parameters, the runtime's dataclasses and the
evaluation's config all read them from here, so they cannot drift apart. Imports nothing of ours
(and nothing heavy: the CLI reads it while building its parser)."""

from __future__ import annotations

DEFAULT_ENCODER = "dinov2-siglip"  # the paper's key: DINOv2 || SigLIP, 2176-d
MODEL_DIR_ENV = "RTCACHE_MODEL_DIR"  # a local directory of model weights (there is no model hub)

# search: retrieve K neighbours from the top M routed datasets, replay the next N actions
MODES = ("hierarchical", "filtered", "exact")
ROUTERS = ("subcentroid", "calibrated", "centroid")
CHOICES = ("best", "mean")
SEARCH_K = 50
SEARCH_M = 3
SEARCH_N = 3
SEARCH_MODE = MODES[0]
DEFAULT_ROUTER = ROUTERS[0]
DEFAULT_CHOICE = CHOICES[0]
KEYS = ("image", "image+state")  # what retrieval ranks by: the frame alone, or with the end-effector position
DEFAULT_KEY = KEYS[0]
STATE_WEIGHT = 1.0  # image+state: score = cosine - STATE_WEIGHT * distance in metres (measured: README, sim)
STATE_POOL = 4  # image+state re-ranks STATE_POOL x k image candidates
CONTROL_K = 16  # a controller re-queries every N steps, so it needs fewer candidates than a one-off search
VINN_K = 5  # the VINN baseline's k (Pari et al.)

HELP = {
    "k": "neighbours to retrieve (after routing)",
    "m": "datasets to route a query to (hierarchical and filtered modes)",
    "n": "stored actions to replay from the chosen neighbour (the snippet's length)",
    "mode": "hierarchical: routed datasets' sampled local indexes; filtered: the full ANN index of the routed "
    "datasets; exact: every stored vector",
    "choice": "best: replay the top neighbour's snippet; mean: average the snippets of the top neighbours",
    "key": "image: rank by the frame's embedding; image+state: also by the distance between the query's and the "
    "candidate's end-effector positions (same dataset only; others by image alone)",
    "state_weight": "image+state: cosine similarity minus this weight times the state distance (m)",
    "router": "subcentroid: best match among each dataset's k-means sub-centroids; calibrated: a z-score against "
    "each dataset's spread; centroid: one mean per dataset (the paper's eq. 3)",
}

# The confidence-aware fallback (runtime/confidence.py): below the threshold, what RT-Cache does
FALLBACKS = ("none", "hold", "vinn", "stop")  # none: act on every retrieval (as before)
MIN_CONFIDENCE = -1.0  # the calibrated margin below which RT-Cache falls back (runtime/confidence.py; README)
BR_HORIZON = 5  # translations the Behavior Retrieval baseline's BC policy predicts per decision
