"""The typed contents of a version manifest beyond its file lists: each dataset's record, and the
derived artifacts per encoder (embeddings, sampled index, ANN segments).

Frozen dataclasses with `to_dict`/`from_dict`: the manifest's JSON is exactly `to_dict()`, so the
content hash (catalog/versions.py) is computed from the same shape every reader sees. A change is a
new value (`dataclasses.replace`, `Artifacts.with_*`), never an edit of a shared dict, so a draft
cannot alter its parent by accident."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Iterable, Mapping, Optional

from lake.ann import FILE_KEYS as ANN_FILE_KEYS


def _known(cls, doc: Mapping[str, Any]) -> dict[str, Any]:
    """The keys of `d` that are fields of `cls` (a manifest may carry keys a newer writer added)."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in doc.items() if k in names}


def _without_datasets(paths: Iterable[str], datasets: set[str]) -> tuple[str, ...]:
    return tuple(p for p in paths if not any(f"/dataset={d}/" in p for d in datasets))


@dataclass(frozen=True)
class DatasetRecord:
    """A dataset's line in the manifest; counts come from the files actually written, and
    ingested + quarantined + filtered + duplicate = episodes_in."""

    hz: float
    kind: str
    status: str  # ingested | filtered
    reason: Optional[str]
    source: str
    input_hash: str
    spec_hash: str
    episodes_in: int = 0
    episodes_ingested: int = 0
    episodes_quarantined: int = 0
    episodes_filtered: int = 0
    episodes_duplicate: int = 0
    steps: int = 0
    frames: int = 0
    frames_dummy: int = 0
    splits: Optional[tuple[str, ...]] = None
    appended_inputs: Optional[tuple[str, ...]] = None  # input hashes of the appends folded into this record

    ACCOUNTED = ("episodes_ingested", "episodes_quarantined", "episodes_filtered", "episodes_duplicate")

    def accounted_episodes(self) -> int:
        """ingested + quarantined + filtered + duplicate: must equal episodes_in."""
        return sum(int(getattr(self, k)) for k in self.ACCOUNTED)

    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        for key in ("splits", "appended_inputs"):
            if doc[key] is None:
                doc.pop(key)
            else:
                doc[key] = list(doc[key])
        return doc

    @staticmethod
    def from_dict(doc: Mapping[str, Any]) -> "DatasetRecord":
        doc = _known(DatasetRecord, doc)
        for key in ("splits", "appended_inputs"):
            if doc.get(key) is not None:
                doc[key] = tuple(doc[key])
        return DatasetRecord(**doc)


@dataclass(frozen=True)
class EmbeddingsArtifact:
    """One encoder's embeddings: which frames files are embedded (path -> dataset) with which
    weights, and the embeddings files that hold them."""

    dim: int
    weights_hash: str
    dtype: str = "float16"
    tiny: bool = False
    files: Mapping[str, str] = field(default_factory=dict)
    outputs: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "weights_hash": self.weights_hash,
            "dtype": self.dtype,
            "tiny": self.tiny,
            "files": dict(sorted(self.files.items())),
            "outputs": sorted(self.outputs),
        }

    @staticmethod
    def from_dict(doc: Mapping[str, Any]) -> "EmbeddingsArtifact":
        doc = _known(EmbeddingsArtifact, doc)
        return EmbeddingsArtifact(
            **{**doc, "dim": int(doc["dim"]), "files": dict(doc.get("files", {})), "outputs": tuple(doc.get("outputs", ()))}
        )

    def without_datasets(self, datasets: set[str]) -> "EmbeddingsArtifact":
        return replace(
            self,
            files={f: ds for f, ds in self.files.items() if ds not in datasets},
            outputs=_without_datasets(self.outputs, datasets),
        )


@dataclass(frozen=True)
class IndexArtifact:
    """One encoder's centroids and sampled local indexes: the parameters, the embeddings files it was
    built from, its files, and per dataset and camera the sampled block's files and routing stats."""

    sample_size: int
    sampling: str
    seed: int
    clusters: int = 16
    built_from: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    datasets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    folded_appends: int = 0  # appends folded in since the last rebuild

    def same_params(self, sample_size: int, sampling: str, seed: int, clusters: int) -> bool:
        return (self.sample_size, self.sampling, self.seed, self.clusters) == (sample_size, sampling, seed, clusters)

    def to_dict(self) -> dict[str, Any]:
        doc = {
            "sample_size": self.sample_size,
            "sampling": self.sampling,
            "seed": self.seed,
            "clusters": self.clusters,
            "built_from": sorted(self.built_from),
            "outputs": sorted(self.outputs),
            "datasets": {ds: dict(cams) for ds, cams in self.datasets.items()},
        }
        if self.folded_appends:
            doc["folded_appends"] = self.folded_appends
        return doc

    @staticmethod
    def from_dict(doc: Mapping[str, Any]) -> "IndexArtifact":
        doc = _known(IndexArtifact, doc)
        return IndexArtifact(
            **{
                **doc,
                "sample_size": int(doc["sample_size"]),
                "seed": int(doc["seed"]),
                "clusters": int(doc.get("clusters", 16)),
                "built_from": tuple(doc.get("built_from", ())),
                "outputs": tuple(doc.get("outputs", ())),
                "datasets": dict(doc.get("datasets", {})),
                "folded_appends": int(doc.get("folded_appends", 0)),
            }
        )

    def without_datasets(self, datasets: set[str]) -> "IndexArtifact":
        return replace(
            self,
            datasets={ds: v for ds, v in self.datasets.items() if ds not in datasets},
            outputs=_without_datasets(self.outputs, datasets),
            built_from=_without_datasets(self.built_from, datasets),
        )


@dataclass(frozen=True)
class AnnArtifact:
    """One encoder's full-memory ANN segments (lake/ann.py): the graph parameters, the
    embeddings files they were built from, and per dataset and camera the list of segment records
    (rows, vectors, ids and, for large segments, index)."""

    params: Mapping[str, int]
    built_from: tuple[str, ...] = ()
    datasets: Mapping[str, Mapping[str, tuple[Mapping[str, Any], ...]]] = field(default_factory=dict)

    def segments(self, dataset: str) -> list[Mapping[str, Any]]:
        return [seg for segs in self.datasets.get(dataset, {}).values() for seg in segs]

    def to_dict(self) -> dict[str, Any]:
        return {
            "params": dict(self.params),
            "built_from": sorted(self.built_from),
            "datasets": {ds: {cam: [dict(s) for s in segs] for cam, segs in cams.items()} for ds, cams in self.datasets.items()},
        }

    @staticmethod
    def from_dict(doc: Mapping[str, Any]) -> "AnnArtifact":
        return AnnArtifact(
            dict(doc.get("params", {})),
            tuple(doc.get("built_from", ())),
            {
                ds: {cam: tuple(dict(s) for s in segs) for cam, segs in cams.items()}
                for ds, cams in doc.get("datasets", {}).items()
            },
        )

    def with_segments(
        self, dataset: str, by_camera: Mapping[str, Iterable[Mapping[str, Any]]], built_from: Iterable[str]
    ) -> "AnnArtifact":
        """These segments added to the dataset's (an append's new rows), and their embeddings files."""
        cams = {cam: tuple(segs) for cam, segs in self.datasets.get(dataset, {}).items()}
        for cam, segs in by_camera.items():
            cams[cam] = cams.get(cam, ()) + tuple(dict(s) for s in segs)
        return replace(
            self, datasets={**self.datasets, dataset: cams}, built_from=tuple(sorted(set(self.built_from) | set(built_from)))
        )

    def without_datasets(self, datasets: set[str]) -> "AnnArtifact":
        return replace(
            self,
            datasets={ds: v for ds, v in self.datasets.items() if ds not in datasets},
            built_from=_without_datasets(self.built_from, datasets),
        )


@dataclass(frozen=True)
class Artifacts:
    """Every derived artifact of a version, each keyed by encoder name."""

    embeddings: Mapping[str, EmbeddingsArtifact] = field(default_factory=dict)
    index: Mapping[str, IndexArtifact] = field(default_factory=dict)
    ann: Mapping[str, AnnArtifact] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for kind in ("embeddings", "index", "ann"):
            arts = getattr(self, kind)
            if arts:
                out[kind] = {enc: art.to_dict() for enc, art in sorted(arts.items())}
        return out

    @staticmethod
    def from_dict(doc: Optional[Mapping[str, Any]]) -> "Artifacts":
        doc = doc or {}
        return Artifacts(
            {k: EmbeddingsArtifact.from_dict(v) for k, v in doc.get("embeddings", {}).items()},
            {k: IndexArtifact.from_dict(v) for k, v in doc.get("index", {}).items()},
            {k: AnnArtifact.from_dict(v) for k, v in doc.get("ann", {}).items()},
        )

    def with_embeddings(self, encoder: str, art: EmbeddingsArtifact) -> "Artifacts":
        return replace(self, embeddings={**self.embeddings, encoder: art})

    def with_index(self, encoder: str, art: IndexArtifact) -> "Artifacts":
        return replace(self, index={**self.index, encoder: art})

    def with_ann(self, encoder: str, art: AnnArtifact) -> "Artifacts":
        return replace(self, ann={**self.ann, encoder: art})

    def file_paths(self) -> dict[str, tuple[str, str]]:
        """Every file the artifacts name (ANN segments, local-index sidecars), lake-relative:
        path -> (kind, dataset). Their sizes and checksums are the manifest's `artifact_files`."""
        out: dict[str, tuple[str, str]] = {}
        for ann in self.ann.values():
            for ds in ann.datasets:
                for seg in ann.segments(ds):
                    out.update({seg[k]: ("ann", ds) for k in ANN_FILE_KEYS if k in seg})
        for idx in self.index.values():
            for ds, cams in idx.datasets.items():
                for rec in cams.values():
                    out.update({rec[k]: ("index", ds) for k in ("vectors", "ids", "centres") if k in rec})
        return out

    def without_datasets(self, datasets: set[str]) -> "Artifacts":
        """Every trace of `datasets` removed (their frames were replaced: re-derive them)."""
        return Artifacts(
            {k: a.without_datasets(datasets) for k, a in self.embeddings.items()},
            {k: a.without_datasets(datasets) for k, a in self.index.items()},
            {k: a.without_datasets(datasets) for k, a in self.ann.items()},
        )
