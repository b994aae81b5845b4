"""`rtcache`: one entry point whose subcommands call the same flows users schedule.

Every command takes --root (default $RTCACHE_ROOT, else ./.rtcache) and --json (one JSON document on
stdout). Errors are one line on stderr and a non-zero exit; set RTCACHE_DEBUG=1 for a trace."""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import sys
from typing import Any, Optional, Sequence

from schemas import defaults


def _quiet_environment(verbose: bool, orchestrated: bool) -> None:
    """Keep library chatter (Prefect, Beam, TensorFlow) off the user's terminal unless asked for.
    Only a command that runs flows imports Prefect (and Beam): the others stay light."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # else TF logs a oneDNN notice before its log level applies
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if verbose:
        for name in ("prefect", "apache_beam"):  # a warm runner's child inherits quiet loggers
            logging.getLogger(name).setLevel(logging.INFO)
        return
    os.environ["PREFECT_LOGGING_LEVEL"] = "CRITICAL"
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    if orchestrated:
        # Prefect configures logging when its flow API is first imported, closing every handler
        # installed before (absl's closes its stream with it): import it first, then quieten
        import prefect.main  # noqa: F401

        logging.getLogger().setLevel(logging.ERROR)
    for name in ("apache_beam", "prefect", "absl", "tensorflow", "distributed", "transformers"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


# Exit codes: 0 done; 1 a check found a mismatch (verify); 2 bad input (a one-line error naming the
# file or option and the cause); 3 an internal error (a bug: RTCACHE_DEBUG=1 shows the trace).
# 4 the environment stopped it (disk full, quota, read-only file system, permission: the line names
# the path); 130 interrupted (Ctrl-C, the shell's convention).
EXIT_MISMATCH, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_ENVIRONMENT, EXIT_INTERRUPTED = 1, 2, 3, 4, 130
ENVIRONMENT_ERRNOS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
}
MAX_ERROR_CHARS = 500
ENCODER_HELP = f"{defaults.DEFAULT_ENCODER} (default), clip, clip.<model name> (a CLIP model in --model-dir), pixels, pixels.<side> (16 by default)"
MODEL_DIR_HELP = (
    f"local model directory (default ${defaults.MODEL_DIR_ENV}, else the one this root remembers from its last embed, "
    "else ROOT/sim/models, else the Hugging Face cache)"
)


def _environment_cause(exc: BaseException):
    """What in an error's chain (its causes and contexts, and the text libraries that re-raise keep)
    is the environment's doing, not a bug: "interrupted", or a line naming the path and the cause."""
    import re

    seen: set[int] = set()
    stack: list[Optional[BaseException]] = [exc]
    while stack:
        e = stack.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, KeyboardInterrupt):
            return "interrupted"
        if isinstance(e, OSError) and e.errno in ENVIRONMENT_ERRNOS:
            return f"{e.filename or 'a file'}: {ENVIRONMENT_ERRNOS[e.errno]} (errno {errno.errorcode[e.errno]})"
        stack += [e.__cause__, e.__context__]
    text = str(exc)
    if "KeyboardInterrupt" in text:
        return "interrupted"
    for code, cause in ENVIRONMENT_ERRNOS.items():
        found = re.search(rf"\[Errno {code}\][^:]*(?::\s*'([^']+)')?", text)
        if found:
            return f"{found.group(1) or 'a file'}: {cause} (errno {errno.errorcode[code]})"
    return None


def one_line(exc: BaseException) -> str:
    """An error as one line of bounded length, whatever the input held, cut at a word boundary (a
    path or URL is shown whole or not at all)."""
    text = " ".join(str(exc).split())
    if len(text) <= MAX_ERROR_CHARS:
        return text
    cut = text.rfind(" ", 0, MAX_ERROR_CHARS - 2)
    return text[: cut if cut > MAX_ERROR_CHARS // 2 else MAX_ERROR_CHARS - 2] + " …"


def default_root() -> str:
    return os.environ.get("RTCACHE_ROOT") or os.path.join(os.getcwd(), ".rtcache")


def _names(value: Optional[str]) -> Optional[list[str]]:
    """A comma-separated option as a list (None when not given)."""
    return [x.strip() for x in value.split(",") if x.strip()] if value else None


def _floats(value: str, option: str, count: int) -> list[float]:
    import math

    from schemas.errors import RTCacheError

    try:
        numbers = [float(x) for x in value.split(",")]
    except ValueError:
        raise RTCacheError(f"{option}: not {count} comma-separated numbers: {value[:40]!r}") from None
    if len(numbers) != count or not all(math.isfinite(x) for x in numbers):
        raise RTCacheError(f"{option}: not {count} finite comma-separated numbers: {value[:40]!r}")
    return numbers


def _positive_int(value, option: str) -> int:
    from schemas.errors import RTCacheError

    try:
        number = int(value)
    except (TypeError, ValueError):
        raise RTCacheError(f"{option}: not an integer: {str(value)[:40]!r}") from None
    if number < 1:
        raise RTCacheError(f"{option} must be at least 1")
    return number


def _emit(args, payload: Any, text: str) -> None:
    if args.json:
        sys.stdout.write(json.dumps(payload, default=str) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


def _cell(value) -> str:
    """A value as a table shows it: whole (an id must be copyable into a WHERE clause), binary as its size."""
    if value is None:
        return ""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(value)} bytes>"
    return str(value)


def _table_text(rows: list[dict], columns: Optional[Sequence[str]] = None) -> str:
    if not rows:
        return "(no rows)"
    cols = list(columns or rows[0].keys())
    cells = [[_cell(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths)).rstrip(), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in cells]
    return "\n".join(lines)


FORMATS = ("table", "csv", "tsv", "markdown", "json")


def _formatted(rows: list[dict], fmt: str) -> str:
    """Rows as csv, tsv (both with a header), a markdown table or the aligned table; every value whole."""
    import csv
    import io

    if fmt == "table":
        return _table_text(rows)
    cols = list(rows[0].keys()) if rows else []
    if fmt == "markdown":

        def esc(value) -> str:
            return _cell(value).replace("|", "\\|").replace("\n", " ")

        lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
        return "\n".join(lines + ["| " + " | ".join(esc(r.get(c)) for c in cols) + " |" for r in rows])
    out = io.StringIO()
    writer = csv.writer(out, delimiter="," if fmt == "csv" else "\t", lineterminator="\n")
    writer.writerow(cols)
    writer.writerows([[_cell(r.get(c)) for c in cols] for r in rows])
    return out.getvalue()


# --- checks before anything starts -----------------------------------------------------------------


def _builders(source: str) -> list[str]:
    from transforms.rlds import builder_dirs, check_source

    dirs = builder_dirs(source)
    for d in dirs:
        check_source(d)
    return [source] if len(dirs) == 1 else [str(d) for d in dirs]


def _check_specs(args) -> None:
    from schemas.spec import load_spec_file

    for path in args.spec or []:
        load_spec_file(path)


def preflight_sources(args) -> None:
    """ingest, build: every --source a builder directory (a folder of dataset folders stands for each
    of them), every --spec file a valid spec; no shard is read and nothing is started."""
    if args.source:
        args.source = [d for src in args.source for d in _builders(src)]
    _check_specs(args)


def preflight_append(args) -> None:
    """append: one builder directory, valid specs, and a ROOT that holds a lake to append to."""
    from catalog.versions import current_version, no_lake_message
    from schemas.errors import RTCacheError

    dirs = _builders(args.source)
    if len(dirs) > 1:
        raise RTCacheError(
            f"{args.source}: a folder of {len(dirs)} datasets; append takes one dataset's builder: "
            + ", ".join(f"--source {d}" for d in dirs[:3])
            + (" ..." if len(dirs) > 3 else "")
        )
    _check_specs(args)
    if current_version(args.root) is None:
        raise RTCacheError(
            no_lake_message(args.root)
            + f"; append adds to a built memory: build one first (rtcache build --source DIR --root {args.root})"
        )


# --- commands ---------------------------------------------------------------------------------------


def cmd_fixtures(args) -> int:
    from transforms.fixtures import DEFAULT_DATASETS, DEFAULT_IMAGE_SIZE, FIXTURE_SPECS, spec_path, write_fixtures

    datasets = _names(args.datasets) or list(DEFAULT_DATASETS)
    size = None if args.image_size == "real" else _positive_int(args.image_size or DEFAULT_IMAGE_SIZE, "--image-size")
    quirks = _names(args.quirks) or []
    paths = write_fixtures(args.out, datasets, args.episodes, args.seed, size, quirks)
    specs = {n: str(spec_path(args.out, n)) for n in datasets if n in FIXTURE_SPECS}
    payload = {
        "out": os.path.abspath(args.out),
        "datasets": {p.parent.name: str(p) for p in paths},
        "specs": specs,
        "episodes": args.episodes,
        "seed": args.seed,
        "image_size": args.image_size or DEFAULT_IMAGE_SIZE,
        "quirks": quirks,
    }
    _emit(args, payload, "\n".join([f"wrote {p}" for p in paths] + [f"wrote {s} (the spec of {n})" for n, s in specs.items()]))
    return 0


def cmd_ingest(args) -> int:
    from flows.ingest import ingest_flow
    from lake.files import lake_dir
    from schemas.errors import RTCacheError

    if not args.source and not args.repair:
        raise RTCacheError("ingest: --source DIR is required (or --repair, to re-ingest the damaged datasets)")

    report = ingest_flow(
        sources=list(args.source or []),
        specs=list(args.spec or []),
        root=args.root,
        pipeline_args=_pipeline_args(args),
        progress=not args.json,
        splits=_names(args.split),
        repair=args.repair,
    )
    if report.get("nothing_damaged"):
        _emit(args, report, f"version {report['version']}: every file intact (sizes and checksums); nothing to repair")
        return 0
    rows = [{"dataset": n, **d} for n, d in report["datasets"].items()]
    head = f"version {report['version']} (parent {report['parent']}), content hash {report['content_hash'][:16]}" + (
        "" if report["created"] else " [unchanged: nothing new to commit]"
    )
    if report["created"] and report["parent"] is None:
        head += f"\ncreated a new lake at {lake_dir(args.root)}"
    cols = [
        "dataset",
        "status",
        "episodes_in",
        "episodes_ingested",
        "episodes_quarantined",
        "episodes_filtered",
        "episodes_duplicate",
        "steps",
        "frames",
        "frames_dummy",
    ]
    _warn_all_quarantined(report)
    notes = [f"repaired: {p}" for p in report.get("repaired", [])]
    notes += [
        f"{ds}: a damaged embeddings/index file cannot come from the source: its derived data was dropped; "
        f"rebuild it with `rtcache embed` and `rtcache index` (or `rtcache build`)"
        for ds in report.get("derived_dropped", [])
    ]
    _emit(args, report, "\n".join([head, _table_text(rows, cols), *notes]))
    return 0


def _warn_all_quarantined(report: dict) -> None:
    """A dataset none of whose episodes landed gets a line on stderr with its reasons: the version
    it is in is committed, but it is not what the user wanted."""
    for name, d in report.get("datasets", {}).items():
        if d.get("status") == "ingested" and d.get("episodes_quarantined") and not d.get("episodes_ingested"):
            reasons = report.get("quarantine_reasons", {}).get(name, {})
            why = "; ".join(f"{n} x {r}" for r, n in reasons.items())
            print(
                f"rtcache: warning: every episode of {name} was quarantined ({d['episodes_quarantined']}): {why}"[
                    :MAX_ERROR_CHARS
                ],
                file=sys.stderr,
            )


def cmd_query(args) -> int:
    from catalog.duck import query, rows_as_json
    from schemas.errors import check_choice

    limit = max(0, args.limit)
    table = query(args.root, args.sql, args.version, limit=limit, timeout_s=max(0.0, args.timeout))
    if limit and table.num_rows > limit:
        table = table.slice(0, limit)
        print(f"rtcache: output truncated at {limit} rows (--limit N; --limit 0 prints every row)", file=sys.stderr)
    fmt = "json" if args.json else check_choice("--format", args.format, FORMATS)
    if fmt == "json":
        sys.stdout.write(json.dumps(rows_as_json(table), default=str) + "\n")
    else:
        sys.stdout.write(_formatted(table.to_pylist(), fmt).rstrip("\n") + "\n")
    return 0


def cmd_versions(args) -> int:
    from catalog.versions import diff_versions, get_version, list_versions

    if args.diff:
        diff = diff_versions(get_version(args.root, args.diff[0]), get_version(args.root, args.diff[1]))
        lines = [
            f"{diff['from']} -> {diff['to']}: content hash {diff['content_hash']['from'][:16]} -> {diff['content_hash']['to'][:16]}"
        ]
        lines += [f"  dataset added: {name}" for name in diff["datasets_added"]] + [
            f"  dataset removed: {name}" for name in diff["datasets_removed"]
        ]
        for name, delta in diff["datasets_changed"].items():
            lines.append(
                f"  dataset {name}: "
                + ", ".join(f"{k} {v['from']} -> {v['to']}" for k, v in delta.items() if k != "input_hash")
                + (" (inputs changed)" if "input_hash" in delta else "")
            )
        lines += [f"  input added: {i['dataset']} {i['path']}" for i in diff["inputs_added"]]
        lines += [f"  input removed: {i['dataset']} {i['path']}" for i in diff["inputs_removed"]]
        lines += [
            f"  {t}: +{x['files_added']} / -{x['files_removed']} files, rows {x['rows_from']} -> {x['rows_to']}"
            for t, x in diff["tables"].items()
        ]
        lines += [f"  artifact {k} changed" for k in diff["artifacts"]]
        _emit(args, diff, "\n".join(lines))
        return 0
    from catalog.versions import no_lake_message
    from lake.files import lake_dir
    from schemas.errors import RTCacheError

    if not (lake_dir(args.root) / "versions").is_dir():
        raise RTCacheError(no_lake_message(args.root))
    versions = [v.summary() for v in list_versions(args.root)]
    text = (
        "\n".join(
            f"{v['id']:>5}  parent {str(v['parent']):>5}  {v['created']}  {v['content_hash'][:16]}  config {v['config_hash'][:8]}  "
            f"{v['operation']:<7} inputs {len(v['inputs'])}  "
            + ", ".join(f"{table}={rows}" for table, rows in v["counts"].items() if rows)
            for v in versions
        )
        or "(no versions)"
    )
    _emit(args, versions, text)
    return 0


def cmd_build(args) -> int:
    from flows.build_memory import build_memory_flow

    url, path = _qdrant_args(args)
    result = build_memory_flow(
        sources=list(args.source),
        specs=list(args.spec or []),
        root=args.root,
        encoder=args.encoder,
        model_dir=args.model_dir,
        sample_size=args.sample_size,
        sampling=args.sampling,
        seed=args.seed,
        clusters=args.clusters,
        batch_size=args.batch_size,
        device=args.device,
        publish=not args.no_publish,
        qdrant_url=url,
        qdrant_path=path,
        mongo_uri=_mongo_uri(args),
        mongo_db=args.mongo_db,
        mongo_collection=args.mongo_collection,
        pipeline_args=_pipeline_args(args),
        splits=_names(args.split),
    )
    result.pop("report_markdown", None)
    _warn_all_quarantined(result.get("ingest", {}))
    head = f"version {result['version']} (parent {result['parent']}), content hash {result['content_hash'][:16]}" + (
        "" if result["created"] else " [unchanged: nothing to rebuild]"
    )
    stages = "stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in result["stages_s"].items())
    _emit(args, result, head + "\n" + _table_text(result["datasets"]) + "\n" + stages)
    return 0


def cmd_append(args) -> int:
    from flows.append_episodes import append_episodes_flow

    url, path = _qdrant_args(args)
    result = append_episodes_flow(
        source=args.source,
        specs=list(args.spec or []),
        root=args.root,
        model_dir=args.model_dir,
        qdrant_url=url,
        qdrant_path=path,
        mongo_uri=_mongo_uri(args),
        mongo_db=args.mongo_db,
        mongo_collection=args.mongo_collection,
        publish=not args.no_publish,
        device=args.device,
        batch_size=args.batch_size,
        pipeline_args=_pipeline_args(args),
        splits=_names(args.split),
    )
    if result["created"]:
        text = (
            f"version {result['version']} (parent {result['parent']}): {result['new_episodes']} new episodes of {result['dataset']} appended, "
            f"{result['quarantined']} quarantined, {result['already_present']} duplicates of episodes already read (not landed again)"
        )
    else:
        text = f"version {result['version']} unchanged: the {result['already_present']} episodes of {result['source']} are already present"
    for key, res in result["published"].items():
        text += f"\npublished to {key}" + (" (incremental)" if res.get("incremental") else " (full catch-up)")
    _emit(args, result, text)
    return 0


def cmd_embed(args) -> int:
    from flows.embed import embed_flow

    result = embed_flow(
        encoder=args.encoder,
        model_dir=args.model_dir,
        root=args.root,
        batch_size=args.batch_size,
        device=args.device,
        pipeline_args=_pipeline_args(args),
    )
    text = (
        f"version {result['version']}: {result['frames_embedded']} frames embedded with {result['encoder']} ({result['dim']}-d), "
        f"{result['frames_quarantined']} quarantined, {result['frames_dummy_skipped']} placeholder frames skipped"
        + ("" if result["created"] else " [nothing new to embed]")
    )
    if result["tiny_random_weights"]:
        text += "\nnote: these are tiny random models (rtcache models init-tiny): a weak key, for tests only"
    _emit(args, result, text)
    return 0


def cmd_index(args) -> int:
    from flows.index import index_flow

    result = index_flow(
        root=args.root,
        encoder=args.encoder,
        sample_size=args.sample_size,
        sampling=args.sampling,
        seed=args.seed,
        clusters=args.clusters,
        version=args.version,
        pipeline_args=_pipeline_args(args),
        ann_kind=args.ann_kind,
    )
    rows = [
        {"dataset": ds, "camera": cam, "frames": st["frames"], "sampled": st["rows"], "fraction": st["fraction"]}
        for ds, cams in result["datasets"].items()
        for cam, st in cams.items()
        if cam != "_dataset"
    ]
    text = f"version {result['version']}: {result['sampling']} local indexes (S={result['sample_size']}, seed {result['seed']}) for {result['encoder']}\n"
    text += _table_text(rows) + "".join(f"\nnote: {n}" for n in result["notes"])
    _emit(args, result, text)
    return 0


def cmd_models_init_tiny(args) -> int:
    from transforms.encoders import write_tiny_models

    written = write_tiny_models(args.out, seed=args.seed)
    _emit(
        args,
        {"out": os.path.abspath(args.out), "models": written},
        "\n".join(f"wrote {repo} -> {path}" for repo, path in written.items())
        + "\nnote: random weights make a weak retrieval key; use them for tests and the offline demo only",
    )
    return 0


def _mongo_uri(args):
    """--mongo-uri, else $RTCACHE_MONGO_URI, as a SecretStr: Prefect records flow parameters, and
    records a secret as ********** (warehouse/secrets.py). A `prefect-secret:<block>` reference is
    read from that block here (flows/secrets.py; Prefect is imported only then)."""
    from flows.secrets import resolve_secret_block
    from warehouse.secrets import mongo_uri_from

    return resolve_secret_block(mongo_uri_from(getattr(args, "mongo_uri", None)))


def _qdrant_args(args) -> tuple:
    return getattr(args, "qdrant_url", None), getattr(args, "qdrant_path", None)


def cmd_publish(args) -> int:
    from flows.publish import publish_flow

    url, path = _qdrant_args(args)
    result = publish_flow(
        root=args.root,
        version=args.version,
        qdrant_url=url,
        qdrant_path=path,
        mongo_uri=_mongo_uri(args),
        mongo_db=args.mongo_db,
        mongo_collection=args.mongo_collection,
    )
    lines = [
        f"published {result['version']} to Qdrant {result['qdrant']['endpoint']}: "
        + ", ".join(f"{c['collection']} ({c['points']} points)" for c in result["qdrant"]["collections"].values())
    ]
    if "mongodb" in result:
        lines.append(f"published {result['mongodb']['documents']} step documents to MongoDB {result['mongodb']['endpoint']}")
    _emit(args, result, "\n".join(lines))
    return 0


def cmd_search(args) -> int:
    import time

    import numpy as np

    from catalog.settings import model_dir_for
    from runtime.factory import make_record_store
    from runtime.memory import Memory
    from runtime.search import SearchParams, StateQuery, load_query_image, search_vector
    from schemas.errors import RTCacheError
    from transforms.encoders import Encoder, resolve_encoder
    from warehouse.publish import qdrant_target
    from warehouse.state import published_version

    image = load_query_image(args.image)
    if args.key == "image+state" and args.state is None:
        raise RTCacheError("--key image+state needs the query's end-effector position: --state x,y,z --state-dataset NAME")
    state = None
    if args.state is not None:
        state = StateQuery(np.asarray(_floats(args.state, "--state", 3), np.float32), args.state_dataset or "")
        if not args.state_dataset:
            raise RTCacheError(
                "--state needs --state-dataset: positions are only compared within the dataset whose frame they are in"
            )
    version = args.version or published_version(args.root)
    memory = Memory.open(args.root, args.encoder, version)
    camera = None if args.any_camera else args.camera
    memory.check_camera(camera)  # an unknown camera fails before the model loads
    started = time.perf_counter()
    info = resolve_encoder(args.encoder, model_dir_for(args.root, args.model_dir))
    memory.check_weights(info.weights_hash, info.part_dirs)
    encoder = Encoder(info, args.device)
    load_ms = (time.perf_counter() - started) * 1e3
    started = time.perf_counter()
    vector = encoder.embed([image])[0]
    embed_ms = (time.perf_counter() - started) * 1e3
    records = make_record_store(args.root, memory.version.id, _mongo_uri(args), args.mongo_db, args.mongo_collection)
    qdrant = None
    url, path = _qdrant_args(args)
    if url or path:
        from warehouse.qdrant import QdrantStore, collection_name

        qdrant = (QdrantStore(qdrant_target(args.root, url, path)), collection_name(args.encoder))
    params = SearchParams(
        args.k,
        args.m,
        args.n,
        args.mode,
        camera,
        args.choice,
        args.weighted,
        args.router,
        args.key,
        args.state_weight,
        args.min_confidence,
    )
    result = search_vector(memory, records, vector, params, qdrant, state)
    result["timing_ms"] = {"model_load": round(load_ms, 3), "embed": round(embed_ms, 3), **result["timing_ms"]}
    rows = [
        {k: nb[k] for k in ("score", "dataset", "episode_id", "step_id", "camera", "short")} for nb in result["neighbours"][:10]
    ]
    text = _table_text(rows) + "\nsnippet:\n" + "\n".join("  " + " ".join(f"{x:+.4f}" for x in a) for a in result["snippet"])
    text += "\ntiming (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in result["timing_ms"].items())
    conf = result["confidence"]
    calibrated = (
        f"margin {conf['margin']:.2f} (p-value {conf['p_value']:.3f})"
        if conf["margin"] is not None
        else "no calibration (a single episode, or indexed before calibration: `rtcache index`)"
    )
    text += (
        f"\nconfidence: best score {conf['score']:.4f} in {conf['dataset']}/{conf['camera']}, {calibrated}"
        f" vs --min-confidence {conf['min_confidence']}: {'close' if conf['above'] else 'NOT close'}"
    )
    _emit(args, result, text)
    return 0


def cmd_verify(args) -> int:
    from catalog.versions import get_version

    if args.lake:
        return _verify_lake(args)
    from warehouse.publish import qdrant_target, verify
    from warehouse.state import published_version

    url, path = _qdrant_args(args)
    version = get_version(args.root, args.version or published_version(args.root))
    mongo_uri = _mongo_uri(args)
    result = verify(
        args.root,
        version,
        qdrant_target(args.root, url, path),
        (mongo_uri, args.mongo_db, args.mongo_collection) if mongo_uri else None,
    )
    text = _table_text(
        [{k: c.get(k) for k in ("store", "dataset", "camera", "lake", "store_count", "sampled", "ok")} for c in result["checks"]]
    )
    _emit(args, result, text + f"\n{'OK' if result['ok'] else 'MISMATCH'}: version {result['version']}")
    return 0 if result["ok"] else EXIT_MISMATCH


def _verify_lake(args) -> int:
    from catalog.invariants import verify_lake
    from catalog.versions import get_version
    from lake.files import lake_dir

    result = verify_lake(lake_dir(args.root), get_version(args.root, args.version), quick=args.quick)
    lines = [f"damaged: {d['path']}: {d['problem']} ({d['table']} of {d['dataset']})" for d in result["damaged_files"]]
    lines += [f"violation: {v['table']} of {v['dataset']}: {v['count']} {v['rule']}" for v in result["violations"]]
    lines.append(
        f"{'OK' if result['ok'] else 'DAMAGED'}: version {result['version']}, {result['files']} files "
        f"({result['checksums']}: {result['files_hashed']} checksums, {result['bytes_hashed'] / 1e6:.1f} MB"
        + (f" at {result['hash_mb_per_s']} MB/s" if result["hash_mb_per_s"] else "")
        + (
            f"; {result['files_without_checksum']} files from before checksums: sizes only"
            if result["files_without_checksum"]
            else ""
        )
        + f"), {len(result['datasets_checked'])} datasets' keys checked"
    )
    _emit(args, result, "\n".join(lines))
    return 0 if result["ok"] else EXIT_MISMATCH


def cmd_server(args) -> int:
    from flows import runner, server

    configured = os.environ.get("PREFECT_API_URL")
    if args.action == "start":
        server.ensure_api(lambda msg: print(msg, file=sys.stderr, flush=True))
        if runner.enabled():
            runner._start_later()  # the warm runner starts when this command exits
    elif args.action == "stop":
        warm = runner.stop()
        stopped = server.stop()
        _emit(
            args,
            {"stopped": stopped is not None, "runner_stopped": warm, "prefect_home": str(server.prefect_home())},
            (f"stopped the local Prefect server at {stopped.ui}" if stopped else "no local Prefect server was running")
            + ("; stopped the warm runner" if warm else ""),
        )
        return 0
    state = server.status()
    state["api_url_from_environment"] = configured
    state["runner"] = runner.status()
    if state.get("api_url_from_environment"):
        text = f"PREFECT_API_URL is set ({state['api_url_from_environment']}): rtcache reports to that server and starts none"
    elif state["running"]:
        text = (
            f"running: {state['ui']} (pid {state['server_pid']}, up {state['uptime_s']:.0f} s, idle {state['idle_s']:.0f} s; "
            f"stops after {state['idle_stop_s']:.0f} s idle); log {state['log']}"
        )
    elif state["starting"]:
        text = f"starting (a command is starting it and waits for it to answer); log {state['log']}"
    else:
        text = f"not running (the next pipeline command starts it; PREFECT_HOME {state['prefect_home']})"
    warm = state["runner"]
    text += "\nwarm runner: " + (
        f"pid {warm['pid']}, up {warm['uptime_s']:.0f} s, preload {warm['preload']}"
        + ("" if warm["fresh"] else " (stale: the code changed; replaced after the next command)")
        if warm["running"]
        else "not running" + ("" if warm["enabled"] else " (RTCACHE_RUNNER=off)")
    )
    _emit(args, state, text)
    return 0


def _one_builder(source: str):
    from schemas.errors import RTCacheError
    from transforms.rlds import builder_dirs, check_source

    dirs = builder_dirs(source)
    if len(dirs) > 1:
        raise RTCacheError(f"{source}: a folder of {len(dirs)} datasets; name one: " + ", ".join(str(d) for d in dirs[:3]))
    return dirs[0], check_source(dirs[0])


def cmd_spec_init(args) -> int:
    """Draft a spec from the builder's features.json: YAML with the guesses to confirm as comments."""
    import yaml

    from schemas.errors import RTCacheError
    from transforms.features import draft_spec, read_features

    builder, name = _one_builder(args.source)
    spec, confirm = draft_spec(name, read_features(builder), args.hz)
    text = "\n".join(
        [f"# A spec drafted by `rtcache spec init` from {builder / 'features.json'}.", "# Confirm before use:"]
        + [f"#   - {line}" for line in confirm]
        + [f"# Then: rtcache spec check --source {args.source} --spec THIS_FILE", ""]
    ) + yaml.safe_dump(spec, sort_keys=False)
    if args.out:
        out = os.path.abspath(args.out)
        if os.path.exists(out) and not args.force:
            raise RTCacheError(f"{out}: exists (--force to overwrite)")
        with open(out, "w") as handle:
            handle.write(text)
    _emit(
        args,
        {"spec": spec, "confirm": confirm, "out": args.out and os.path.abspath(args.out)},
        text if not args.out else f"wrote {os.path.abspath(args.out)}\n" + "\n".join(f"confirm: {c}" for c in confirm),
    )
    return 0


def cmd_spec_check(args) -> int:
    """A spec against a builder: its name, and every key it names (exists, kind, size)."""
    from schemas.errors import RTCacheError
    from schemas.spec import load_spec_file
    from transforms.features import check_spec, read_features

    builder, name = _one_builder(args.source)
    spec = load_spec_file(args.spec)
    if spec.name != name:
        raise RTCacheError(
            f"{args.spec}: the spec's name is {spec.name!r} but the builder's dataset_info.json says {name!r}: they must match"
        )
    check_spec(spec, read_features(builder), args.spec)
    payload = {
        "ok": True,
        "spec": os.path.abspath(args.spec),
        "source": str(builder),
        "dataset": name,
        "cameras": spec.cameras,
        "action": spec.action.kind,
        "filtered": spec.filter_reason,
    }
    text = f"OK: {args.spec} fits {builder} ({name}: cameras {', '.join(spec.cameras) or 'none'}, action {spec.action.kind})"
    if spec.filter_reason:
        text += f"; the dataset will be filtered: {spec.filter_reason}"
    _emit(args, payload, text)
    return 0


# a step shows the frame stored under its frame_step (each source frame is stored once)
SHOWN_AT_STEP = (
    "step_id IN (SELECT s.frame_step FROM steps s WHERE s.dataset = frames.dataset "
    "AND s.episode_id = frames.episode_id AND s.step_id = ?)"
)


def cmd_frames_export(args) -> int:
    """One stored frame out of the lake as an image file (a query image for `rtcache search`)."""
    from pathlib import Path

    from catalog.duck import connect
    from lake.files import lake_dir
    from schemas.errors import RTCacheError

    out = Path(args.out).resolve()
    lake = lake_dir(args.root).resolve()
    if out == lake or lake in out.parents:
        raise RTCacheError(f"{out}: inside the lake; the lake changes only through a commit")
    con, version = connect(args.root, args.version)
    try:
        where, params = ["NOT dummy"], []
        for column, value in (
            ("dataset", args.dataset),
            ("episode_id", args.episode),
            ("step_id", args.step),
            ("camera", args.camera),
        ):
            if value is not None:
                where.append(f"{column} = ?" if column != "step_id" else SHOWN_AT_STEP)
                params.append(value)
        row = con.execute(
            f"SELECT dataset, episode_id, step_id, camera, jpeg FROM frames WHERE {' AND '.join(where)} "
            "ORDER BY dataset, episode_id, step_id, camera LIMIT 1",
            params,
        ).fetchone()
    finally:
        con.close()
    if row is None:
        asked = ", ".join(
            f"{k} {v!r}"
            for k, v in (("dataset", args.dataset), ("episode", args.episode), ("step", args.step), ("camera", args.camera))
            if v is not None
        )
        raise RTCacheError(f"{args.root}: no stored frame in {version.id}" + (f" with {asked}" if asked else ""))
    dataset, episode, step, camera, data = row
    if out.suffix.lower() in (".jpg", ".jpeg"):
        out.write_bytes(data)  # the stored bytes, as ingested
    else:
        import io

        from PIL import Image

        Image.open(io.BytesIO(data)).convert("RGB").save(out)
    payload = {
        "out": str(out),
        "dataset": dataset,
        "episode_id": episode,
        "step_id": step,
        "camera": camera,
        "version": version.id,
    }
    _emit(args, payload, f"wrote {out}: {dataset} episode {episode} step {step} camera {camera} ({version.id})")
    return 0


def cmd_gc(args) -> int:
    from catalog.gc import collect

    result = collect(args.root, dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    lines = [f"{verb} {p}" for p in result["files"] + result["folders"]]
    lines.append(
        f"{verb} {len(result['files'])} files and {len(result['folders'])} staging folders ({result['bytes'] / 1e6:.1f} MB) "
        "that no version references"
    )
    _emit(args, result, "\n".join(lines))
    return 0


def _eval_config(args, **over):
    from flows.evaluation.config import EvalConfig

    def names(option):
        return [x.strip() for x in option.split(",") if x.strip()]

    return EvalConfig(
        protocol=over.get("protocol", getattr(args, "protocol", "few-shot")),
        views=over.get("views") or names(args.views),
        objects=over.get("objects") or names(args.objects),
        trials=over.get("trials", getattr(args, "trials", 1)),
        controllers=over.get("controllers") or names(args.controllers),
        horizons=over.get("horizons") or [int(h) for h in names(args.horizons)],
        seed=args.seed,
        encoder=args.encoder,
        model_dir=args.model_dir,
        mode=args.mode,
        m=args.m,
        k=args.k,
        vinn_k=args.vinn_k,
        choice=args.choice,
        router=args.router,
        image_size=args.image_size,
        key=args.key,
        state_weight=args.state_weight,
        server=getattr(args, "server", None),
        fallback=args.fallback,
        min_confidence=args.min_confidence,
    )


def _require_demos(args) -> None:
    """sim replays the expert demos it finds in the memory: refuse a memory without them, naming the
    command that records and appends them (it builds the evaluation's memory first when ROOT is empty)."""
    from catalog.versions import get_version
    from schemas.errors import RTCacheError
    from sim.demos import DEMO_DATASET

    version = get_version(args.root, args.version)
    if DEMO_DATASET not in version.datasets:
        raise RTCacheError(
            f"{args.root}: this memory holds no simulated demos ({DEMO_DATASET}), so nothing in it shows the task; "
            f"record and append them with: rtcache eval --root {args.root} --encoder {args.encoder} --views {args.view} "
            f"--objects {args.object} --trials 1 --horizons {args.horizon} --controllers rtcache"
        )


def cmd_sim(args) -> int:
    from flows.evaluation.config import CONTROLLERS as CONTROLLERS_ALL
    from flows.evaluation.memory import eval_model_dir, load_runtime
    from runtime.factory import make_controller
    from schemas.errors import check_choice
    from sim.conditions import trial_conditions
    from sim.rollout import run_episode
    from sim.scene import OBJECTS, VIEWS, PandaScene

    check_choice("view", args.view, VIEWS)
    check_choice("object", args.object, OBJECTS)
    check_choice("controller", args.controller, CONTROLLERS_ALL)
    if args.record:
        from sim.recording import check_record_path

        check_record_path(args.record)
    cfg = _eval_config(
        args, views=[args.view], objects=[args.object], controllers=[args.controller], horizons=[args.horizon], trials=1
    )
    cfg.check()
    spec = cfg.controller_spec(args.controller, args.view, args.horizon)
    if args.server:  # the memory and the encoder are the server's
        from serve.client import RemoteController, ServeClient

        client = ServeClient(args.server, token=os.environ.get("RTCACHE_SERVE_TOKEN"))
        ctrl, version = RemoteController(client, spec, version=args.version), client.request("health")["version"]
    else:
        _require_demos(args)
        cfg.model_dir = eval_model_dir(args.root, cfg.encoder, cfg.model_dir)
        memory, records, encoder = load_runtime(args.root, cfg, args.version)
        memory.check_camera(args.view)
        if args.controller == "br":  # trained on this memory's demos once, then loaded from ROOT
            from dataclasses import replace

            from flows.evaluation.behavior import br_policy
            from flows.evaluation.memory import ZERO_SHOT_EXCLUDED

            policy, _ = br_policy(args.root, memory.version.id, cfg.encoder, args.view, ZERO_SHOT_EXCLUDED)
            spec = replace(spec, policy=policy)
        ctrl, version = make_controller(spec, memory, records, encoder), memory.version.id
    scene = PandaScene(args.image_size)
    frames: list = []
    try:
        episode = run_episode(
            scene,
            ctrl,
            trial_conditions(args.seed, args.view, args.object, args.trial, cfg.placement),
            args.view,
            frames_out=frames,
        )
    finally:
        scene.close()
    if args.record:
        from sim.recording import write_recording

        write_recording(args.record, frames, episode.horizon)
    payload = {
        ("object" if k == "obj" else k): getattr(episode, k)  # `object`, as rtcache eval's rows name it
        for k in (
            "controller",
            "horizon",
            "view",
            "obj",
            "outcome",
            "steps",
            "decisions",
            "sim_time_s",
            "completion_time_s",
            "compute_ms",
            "path_length_m",
            "deviation_m",
            "timing_ms",
        )
    }
    payload["final_ee"], payload["goal"], payload["version"], payload["record"] = (
        episode.path[-1],
        episode.goal,
        version,
        args.record,
    )
    _emit(
        args,
        payload,
        f"{episode.controller} N={episode.horizon} {episode.view}/{episode.obj}: {episode.outcome} after {episode.steps} actions, "
        f"{episode.decisions} decisions, {episode.compute_ms:.1f} ms decision compute"
        + (f"; recorded {args.record}" if args.record else ""),
    )
    return 0


def cmd_serve(args) -> int:
    """The long-lived retrieval server (serve/server.py); runs until SIGTERM or Ctrl-C."""
    from serve.server import serve_root

    serve_root(
        args.root,
        args.host,
        args.port,
        args.encoder,
        args.model_dir,
        args.device,
        load_model=not args.no_encoder,
        default_mode=args.mode,
        cold_wait_ms=args.cold_wait_ms,
    )
    return 0


def cmd_eval(args) -> int:
    from dataclasses import asdict

    from flows.evaluate import evaluate_flow

    cfg = _eval_config(args)
    cfg.check()
    doc = evaluate_flow(root=args.root, out=args.out, **asdict(cfg))  # every field: none left at a default
    rows = [
        {
            **{k: r[k] for k in ("controller", "horizon", "view", "trials", "success_rate")},
            "ci95": f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]",
            "median_time_s": r["median_time_s"],
            "abstained": r["outcomes"]["abstained"],
        }
        for r in doc["rows"]
        if r["object"] == "all"
    ]
    budget = [
        {k: b[k] for k in ("controller", "gradient_updates", "train_wall_s", "parameters", "bytes_on_disk", "decision_ms")}
        for b in doc.get("budget", [])
    ]
    ceiling = ", ".join(
        f"{r['view']} {r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
        for r in doc.get("nearest_demo_replay", [])
        if r["object"] == "all"
    )
    _emit(
        args,
        doc,
        _table_text(rows)
        + (f"\nnearest-demo replay ceiling: {ceiling}" if ceiling else "")
        + ("\ncompute and storage budget:\n" + _table_text(budget) if budget else "")
        + (f"\nreport: {doc['report']['report']}" if doc.get("report") else ""),
    )
    return 0


def cmd_anchor(args) -> int:
    from flows.evaluation.anchoring import anchoring
    from flows.evaluation.memory import eval_model_dir
    from schemas.errors import check_choice
    from sim.scene import VIEWS

    cfg = _eval_config(args, objects=["mug"], controllers=["rtcache"], horizons=[args.horizon], trials=args.trials)
    for version in cfg.views:
        check_choice("view", version, VIEWS)
    cfg.model_dir = eval_model_dir(args.root, cfg.encoder, cfg.model_dir)
    result = anchoring(args.root, cfg, list(cfg.views), args.trials)
    _emit(
        args,
        result,
        f"push task, RT-Cache N={result['horizon']}, encoder {result['encoder']}; block starts {result['start_distance_m']} m from the target\n"
        + _table_text(result["summary"]),
    )
    return 0


def _pipeline_args(args) -> list[str]:
    out = []
    if args.runner:
        out.append(f"--runner={args.runner}")
    if args.dask_address:
        out.append(f"--dask_client_address={args.dask_address}")
    for opt in args.pipeline_option or []:
        out.append(opt if opt.startswith("--") else f"--{opt}")
    return out


def add_search_options(parser: argparse.ArgumentParser, k: int) -> None:
    """--k/--m/--mode/--router/--choice, their defaults and help from schemas/defaults.py."""
    parser.add_argument("--k", type=int, default=k, help=f"{defaults.HELP['k']} (default {k})")
    parser.add_argument("--m", type=int, default=defaults.SEARCH_M, help=f"{defaults.HELP['m']} (default {defaults.SEARCH_M})")
    parser.add_argument("--mode", choices=defaults.MODES, default=defaults.SEARCH_MODE, help=defaults.HELP["mode"])
    parser.add_argument("--router", choices=defaults.ROUTERS, default=defaults.DEFAULT_ROUTER, help=defaults.HELP["router"])
    parser.add_argument("--choice", choices=defaults.CHOICES, default=defaults.DEFAULT_CHOICE, help=defaults.HELP["choice"])
    parser.add_argument("--key", choices=defaults.KEYS, default=defaults.DEFAULT_KEY, help=defaults.HELP["key"])
    parser.add_argument(
        "--state-weight",
        type=float,
        default=defaults.STATE_WEIGHT,
        help=f"{defaults.HELP['state_weight']} (default {defaults.STATE_WEIGHT})",
    )
    parser.add_argument(
        "--min-confidence",
        type=float,
        default=defaults.MIN_CONFIDENCE,
        help="confidence threshold, in the calibrated margin of the best score over held-out in-domain frames' best scores "
        f"(0: as low as the worst of them, 1: typical; default {defaults.MIN_CONFIDENCE})",
    )


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rtcache")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--root", default=None, help="lake root (default $RTCACHE_ROOT, else ./.rtcache)")
    common.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    common.add_argument("--verbose", action="store_true", help="show library logs")

    beam_opts = argparse.ArgumentParser(add_help=False)
    beam_opts.add_argument(
        "--runner", default=None, help="Beam runner (default FnApiRunner, in-process; DaskRunner, DataflowRunner, ...)"
    )
    beam_opts.add_argument("--dask-address", default=None, help="dask.distributed scheduler address for DaskRunner")
    beam_opts.add_argument(
        "--pipeline-option",
        action="append",
        metavar="KEY=VALUE",
        help="any other Beam pipeline option, passed through (repeatable)",
    )

    stores = argparse.ArgumentParser(add_help=False)
    stores.add_argument("--qdrant-url", default=None, help="Qdrant server URL (API key from $RTCACHE_QDRANT_API_KEY)")
    stores.add_argument("--qdrant-path", default=None, help="embedded Qdrant directory (default ROOT/qdrant)")
    stores.add_argument(
        "--mongo-uri",
        default=None,
        help="MongoDB URI, or prefect-secret:<Secret block> (default $RTCACHE_MONGO_URI; none: the lake). "
        "Never stored: Prefect records it as **********",
    )
    stores.add_argument("--mongo-db", default="rtcache")
    stores.add_argument("--mongo-collection", default="steps")

    parser = argparse.ArgumentParser(prog="rtcache", description="RT-Cache: robot experience as a retrievable memory.")
    parser.add_argument("--version", action="version", version=f"rtcache {_package_version()}", help="the package's version")
    sub = parser.add_subparsers(dest="command", required=True)

    fixtures_cmd = sub.add_parser("fixtures", parents=[common], help="write synthetic Open-X-shaped RLDS datasets")
    fixtures_cmd.add_argument("--out", required=True)
    fixtures_cmd.add_argument("--datasets", default=None, help="comma-separated names (default: all fixture datasets)")
    fixtures_cmd.add_argument("--episodes", type=int, default=4)
    fixtures_cmd.add_argument("--seed", type=int, default=0)
    fixtures_cmd.add_argument("--image-size", default=None, help="longest image side in px (default 64), or 'real'")
    fixtures_cmd.add_argument(
        "--quirks",
        default=None,
        help="comma-separated quirks of real exports: int_ids (episode ids unique only per file path), "
        "val_repeats_train (a val split repeating train), dummy_frames (a missing camera's placeholder frames)",
    )
    fixtures_cmd.set_defaults(func=cmd_fixtures)

    ingest_cmd = sub.add_parser("ingest", parents=[common, beam_opts], help="ingest RLDS builder dirs into a new lake version")
    ingest_cmd.add_argument("--source", action="append", help="tfds builder directory (repeatable)")
    ingest_cmd.add_argument(
        "--repair",
        action="store_true",
        help="check every dataset of the current version (sizes and checksums) and re-ingest the damaged ones "
        "from their recorded sources (or the --source given); reports what it repaired",
    )
    ingest_cmd.add_argument("--spec", action="append", help="dataset spec file, JSON or YAML (repeatable)")
    ingest_cmd.add_argument("--split", default=None, help="comma-separated tfds splits to read (default: every split)")
    ingest_cmd.set_defaults(func=cmd_ingest, orchestrated=True, preflight=preflight_sources)

    query_cmd = sub.add_parser("query", parents=[common], help="run SQL on the catalog views")
    query_cmd.add_argument("sql")
    query_cmd.add_argument("--version", default=None, help="pin a version (id, number or content-hash prefix)")
    query_cmd.add_argument("--limit", type=int, default=10_000, help="rows printed at most (default 10000; 0: every row)")
    query_cmd.add_argument(
        "--format", default="table", help="table (default), csv, tsv, markdown or json (= --json); values whole"
    )
    query_cmd.add_argument(
        "--timeout", type=float, default=60.0, help="seconds before the query is interrupted (default 60; 0: none)"
    )
    query_cmd.set_defaults(func=cmd_query)

    versions_cmd = sub.add_parser("versions", parents=[common], help="list lake versions (lineage), oldest first")
    versions_cmd.add_argument("--diff", nargs=2, metavar=("A", "B"), default=None, help="what changed from version A to B")
    versions_cmd.set_defaults(func=cmd_versions)

    embed_cmd = sub.add_parser("embed", parents=[common, beam_opts], help="embed lake frames (RunInference) into a new version")
    embed_cmd.add_argument("--encoder", default=defaults.DEFAULT_ENCODER, help=ENCODER_HELP)
    embed_cmd.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    embed_cmd.add_argument("--batch-size", type=int, default=64)
    embed_cmd.add_argument("--device", default="auto", help="auto (CUDA + float16 when present, else CPU float32), cpu, cuda")
    embed_cmd.set_defaults(func=cmd_embed, orchestrated=True)

    index_cmd = sub.add_parser("index", parents=[common, beam_opts], help="build centroids and sampled local indexes")
    index_cmd.add_argument("--encoder", default=defaults.DEFAULT_ENCODER, help=ENCODER_HELP)
    index_cmd.add_argument("--sample-size", type=int, default=5000)
    index_cmd.add_argument("--sampling", choices=["random", "cluster"], default="random")
    index_cmd.add_argument("--seed", type=int, default=0)
    index_cmd.add_argument("--clusters", type=int, default=16, help="k of k-means for --sampling cluster")
    index_cmd.add_argument("--version", default=None, help="build from this version's embeddings (default: current)")
    index_cmd.add_argument(
        "--ann-kind",
        choices=["ivf-rabitq", "hnsw"],
        default="ivf-rabitq",
        help="full-memory index of each segment: compact IVF-RaBitQ (~290 B a frame in RAM) or float16 HNSW (~9 KB)",
    )
    index_cmd.set_defaults(func=cmd_index, orchestrated=True)

    build_cmd = sub.add_parser(
        "build", parents=[common, beam_opts, stores], help="rebuild the memory: ingest, embed, index, publish"
    )
    build_cmd.add_argument("--source", action="append", required=True, help="tfds builder directory (repeatable)")
    build_cmd.add_argument("--spec", action="append", help="dataset spec file, JSON or YAML (repeatable)")
    build_cmd.add_argument("--split", default=None, help="comma-separated tfds splits to read (default: every split)")
    build_cmd.add_argument("--encoder", default=defaults.DEFAULT_ENCODER, help=ENCODER_HELP)
    build_cmd.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    build_cmd.add_argument("--sample-size", type=int, default=5000)
    build_cmd.add_argument("--sampling", choices=["random", "cluster"], default="random")
    build_cmd.add_argument("--seed", type=int, default=0)
    build_cmd.add_argument("--clusters", type=int, default=16)
    build_cmd.add_argument("--batch-size", type=int, default=64)
    build_cmd.add_argument("--device", default="auto")
    build_cmd.add_argument("--no-publish", action="store_true", help="stop after the lake version (publish later)")
    build_cmd.set_defaults(func=cmd_build, orchestrated=True, preflight=preflight_sources)

    append_cmd = sub.add_parser(
        "append", parents=[common, beam_opts, stores], help="append new episodes (RLDS dir) to the memory"
    )
    append_cmd.add_argument("--source", required=True, help="tfds builder directory of the new episodes")
    append_cmd.add_argument("--spec", action="append", help="spec file when the dataset is not in the registry")
    append_cmd.add_argument("--split", default=None, help="comma-separated tfds splits to read (default: every split)")
    append_cmd.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    append_cmd.add_argument("--batch-size", type=int, default=64)
    append_cmd.add_argument("--device", default="auto")
    append_cmd.add_argument("--no-publish", action="store_true", help="do not upsert into the published targets")
    append_cmd.set_defaults(func=cmd_append, orchestrated=True, preflight=preflight_append)

    publish_cmd = sub.add_parser("publish", parents=[common, stores], help="publish a version to Qdrant (and MongoDB)")
    publish_cmd.add_argument("--version", default=None)
    publish_cmd.set_defaults(func=cmd_publish, orchestrated=True)

    search_cmd = sub.add_parser("search", parents=[common, stores], help="retrieve neighbours and an N-step snippet for a frame")
    search_cmd.add_argument("--image", required=True)
    search_cmd.add_argument("--camera", default="front", help="camera role of the query (frames of that role only)")
    search_cmd.add_argument("--any-camera", action="store_true", help="search frames of every camera role")
    add_search_options(search_cmd, defaults.SEARCH_K)
    search_cmd.add_argument(
        "--n", type=int, default=defaults.SEARCH_N, help=f"{defaults.HELP['n']} (default {defaults.SEARCH_N})"
    )
    search_cmd.add_argument("--weighted", action="store_true", help="with --choice mean: a similarity-weighted mean")
    search_cmd.add_argument("--encoder", default=defaults.DEFAULT_ENCODER, help=ENCODER_HELP)
    search_cmd.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    search_cmd.add_argument("--device", default="auto")
    search_cmd.add_argument("--version", default=None, help="pin a memory version (default: the latest published)")
    search_cmd.add_argument("--state", default=None, help="with --key image+state: the query's end-effector position x,y,z")
    search_cmd.add_argument("--state-dataset", default=None, help="the dataset whose frame (and units) --state is in")
    search_cmd.set_defaults(func=cmd_search)

    verify_cmd = sub.add_parser("verify", parents=[common, stores], help="cross-check counts and ids: lake vs Qdrant vs MongoDB")
    verify_cmd.add_argument("--version", default=None)
    verify_cmd.add_argument(
        "--lake",
        action="store_true",
        help="check the lake version itself: every listed file present and intact (its SHA-256 recomputed), keys unique, "
        "references whole",
    )
    verify_cmd.add_argument("--quick", action="store_true", help="with --lake: sizes and Parquet footers only, no checksum")
    verify_cmd.set_defaults(func=cmd_verify)

    server_cmd = sub.add_parser("server", parents=[common], help="the local Prefect server rtcache starts on first use")
    server_cmd.add_argument("action", choices=["status", "start", "stop"], nargs="?", default="status")
    server_cmd.set_defaults(func=cmd_server)

    gc_cmd = sub.add_parser("gc", parents=[common], help="remove lake files no version references, and dead runs' staging")
    gc_cmd.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    gc_cmd.set_defaults(func=cmd_gc)

    ctl = argparse.ArgumentParser(add_help=False)
    ctl.add_argument(
        "--encoder",
        default=defaults.DEFAULT_ENCODER,
        help="dinov2-siglip (tiny random models unless --model-dir), clip, pixels, pixels.<side>",
    )
    ctl.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    add_search_options(ctl, defaults.CONTROL_K)
    ctl.add_argument(
        "--vinn-k", type=int, default=defaults.VINN_K, help=f"neighbours the VINN baseline averages (default {defaults.VINN_K})"
    )
    ctl.add_argument(
        "--fallback",
        choices=defaults.FALLBACKS,
        default="none",
        help="RT-Cache below the confidence threshold (--min-confidence): hold (one zero action) or stop (none), both handing over "
        "(outcome 'abstained'), vinn (the VINN baseline decides), none (always act; the default)",
    )
    ctl.add_argument("--seed", type=int, default=0)
    ctl.add_argument("--image-size", type=int, default=128)

    sim_cmd = sub.add_parser("sim", parents=[common, ctl], help="run one simulated Panda episode with a controller")
    sim_cmd.add_argument("--view", default="wrist")
    sim_cmd.add_argument("--protocol", default="few-shot", help="few-shot, paper or zero-shot: where the trial's object stands")
    sim_cmd.add_argument("--object", default="mug")
    sim_cmd.add_argument("--controller", default="rtcache")
    sim_cmd.add_argument("--horizon", type=int, default=3)
    sim_cmd.add_argument("--trial", type=int, default=0, help="which seeded test condition")
    sim_cmd.add_argument("--version", default=None)
    sim_cmd.add_argument("--record", default=None, help="write the active view as out.mp4 (H.264) or out.gif")
    sim_cmd.add_argument("--server", default=None, help="decide through a running `rtcache serve` (ws://host:port)")
    sim_cmd.set_defaults(func=cmd_sim)

    eval_cmd = sub.add_parser("eval", parents=[common, ctl], help="the paper's evaluation protocol in simulation")
    eval_cmd.add_argument(
        "--protocol",
        default="few-shot",
        help="few-shot (demos in the memory, uniform test placements), paper (test objects at the demos' spots, a few cm off, "
        "any yaw) or zero-shot (no in-domain frames)",
    )
    eval_cmd.add_argument(
        "--views",
        default="wrist,side,front",
        help="any of wrist, side, front, side_hand, front_hand (the fixed cameras re-aimed at the hand)",
    )
    eval_cmd.add_argument("--objects", default="bottle,mug,bowl")
    eval_cmd.add_argument("--trials", type=int, default=3)
    eval_cmd.add_argument(
        "--controllers",
        default="rtcache,vinn",
        help="any of rtcache, vinn, br (Behavior Retrieval: trained once, cached under ROOT)",
    )
    eval_cmd.add_argument("--horizons", default="1,3,5")
    eval_cmd.add_argument("--out", default=None, help="report directory (plots, report.md, eval.json)")
    eval_cmd.add_argument(
        "--server",
        default=None,
        help="decide through a running `rtcache serve` of this ROOT (ws://host:port); the memory is prepared here",
    )
    eval_cmd.set_defaults(func=cmd_eval, orchestrated=True)

    anchor_cmd = sub.add_parser(
        "anchor", parents=[common, ctl], help="single-episode anchoring: a push task before/after one appended demo"
    )
    anchor_cmd.add_argument("--views", default="wrist,side,front")
    anchor_cmd.add_argument("--trials", type=int, default=3)
    anchor_cmd.add_argument("--horizon", type=int, default=3)
    anchor_cmd.set_defaults(func=cmd_anchor, orchestrated=True)

    spec_cmd = sub.add_parser("spec", help="draft a dataset spec from a builder's features, or check one against it")
    spec_sub = spec_cmd.add_subparsers(dest="spec_command", required=True)
    spec_init_cmd = spec_sub.add_parser("init", parents=[common], help="draft a spec from the builder's features.json")
    spec_init_cmd.add_argument("--source", required=True, help="tfds builder directory")
    spec_init_cmd.add_argument("--hz", type=float, default=None, help="the dataset's control rate (not in features.json)")
    spec_init_cmd.add_argument("--out", default=None, help="write the draft here (YAML); default: print it")
    spec_init_cmd.add_argument("--force", action="store_true", help="overwrite --out")
    spec_init_cmd.set_defaults(func=cmd_spec_init)
    spec_check_cmd = spec_sub.add_parser("check", parents=[common], help="check a spec against the builder it is for")
    spec_check_cmd.add_argument("--source", required=True, help="tfds builder directory")
    spec_check_cmd.add_argument("--spec", required=True, help="spec file (JSON or YAML)")
    spec_check_cmd.set_defaults(func=cmd_spec_check)

    frames_cmd = sub.add_parser("frames", help="stored frames")
    frames_sub = frames_cmd.add_subparsers(dest="frames_command", required=True)
    export_cmd = frames_sub.add_parser("export", parents=[common], help="write one stored frame as an image (a query for search)")
    export_cmd.add_argument("--out", required=True, help="image file: .png (decoded), .jpg (the stored bytes)")
    export_cmd.add_argument("--dataset", default=None)
    export_cmd.add_argument("--episode", default=None, help="episode id (default: the first)")
    export_cmd.add_argument("--step", type=int, default=None, help="step id (default: the first)")
    export_cmd.add_argument("--camera", default=None, help="camera role (default: the first)")
    export_cmd.add_argument("--version", default=None, help="pin a version (id, number or content-hash prefix)")
    export_cmd.set_defaults(func=cmd_frames_export)

    serve_cmd = sub.add_parser(
        "serve", parents=[common], help="serve search and decide over a websocket (msgpack-numpy), following appends"
    )
    serve_cmd.add_argument("--host", default="127.0.0.1", help="address to bind (beyond loopback: $RTCACHE_SERVE_TOKEN required)")
    serve_cmd.add_argument("--port", type=int, default=8765)
    serve_cmd.add_argument("--encoder", default=None, help="the memory's encoder (default: its only one)")
    serve_cmd.add_argument("--model-dir", default=None, help=MODEL_DIR_HELP)
    serve_cmd.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    serve_cmd.add_argument("--mode", default=None, help="the search mode of a request that names none (default: search's own)")
    serve_cmd.add_argument("--no-encoder", action="store_true", help="load no model: answer vector queries only")
    serve_cmd.add_argument(
        "--cold-wait-ms",
        type=float,
        default=None,
        help="a query waits for rows the disk has not read until the disk has stood still this long (or 500 ms "
        "in all), then ranks those left by their codes (the answer's late_rows; default: waits for the disk)",
    )
    serve_cmd.set_defaults(func=cmd_serve)

    models_cmd = sub.add_parser("models", help="model utilities")
    msub = models_cmd.add_subparsers(dest="models_command", required=True)
    init_tiny_cmd = msub.add_parser("init-tiny", parents=[common], help="write tiny random DINOv2, SigLIP and CLIP models")
    init_tiny_cmd.add_argument("--out", required=True)
    init_tiny_cmd.add_argument("--seed", type=int, default=0)
    init_tiny_cmd.set_defaults(func=cmd_models_init_tiny)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.root = os.path.abspath(args.root or default_root())
    orchestrated = getattr(args, "orchestrated", False)
    if orchestrated:
        from flows.runner import run as run_warm

        code = run_warm(argv)  # the warm runner (flows/runner.py; its child runs the checks below); None: run here
        if code is not None:
            return code
    from schemas.errors import RTCacheError

    if getattr(args, "preflight", None):  # input checked in milliseconds, before any server or heavy import
        try:
            args.preflight(args)
        except RTCacheError as exc:
            print(f"rtcache: error: {one_line(exc)}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        if orchestrated:
            from flows.server import ensure_api

            ensure_api(lambda msg: print(msg, file=sys.stderr, flush=True))
        _quiet_environment(args.verbose, orchestrated)
        return args.func(args)
    except RTCacheError as exc:
        print(f"rtcache: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("rtcache: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # the interface is one line, never a trace
        if os.environ.get("RTCACHE_DEBUG"):
            raise
        cause = _environment_cause(exc)
        if cause == "interrupted":  # a Ctrl-C that a library (Beam, Prefect) wrapped in its own error
            print("rtcache: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        if cause:
            print(f"rtcache: error: {one_line(cause)}", file=sys.stderr)
            return EXIT_ENVIRONMENT
        print(
            f"rtcache: internal error: {type(exc).__name__}: {one_line(exc)} (set RTCACHE_DEBUG=1 for the trace)", file=sys.stderr
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
