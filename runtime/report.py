"""The evaluation report: PNG plots a reader of the paper expects, and a markdown page tying them
together (outcome matrix, completion-time box plots, 3-D end-effector paths, retrieved-frame strips)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(c: str, h: int) -> str:
    return f"RT-Cache N={h}" if c == "rtcache" else "VINN"


def outcome_matrix(path: Path, rows: list[dict]) -> None:
    plt = _plt()
    cells = [r for r in rows if r["view"] != "all" and r["object"] != "all"]
    keys = sorted({(r["controller"], r["horizon"]) for r in cells})
    cols = sorted({(r["view"], r["object"]) for r in cells})
    grid = np.full((len(keys), len(cols)), np.nan)
    fig, ax = plt.subplots(figsize=(1.3 * len(cols) + 2, 0.8 * len(keys) + 1.5))
    for r in cells:
        i, j = keys.index((r["controller"], r["horizon"])), cols.index((r["view"], r["object"]))
        grid[i, j] = r["success_rate"]
        k = r["outcomes"]["success"]
        t = f"\n{r['median_time_s']:.2f}s" if r["median_time_s"] is not None else ""
        ax.text(j, i, f"{k}/{r['trials']}{t}", ha="center", va="center", fontsize=8)
    ax.imshow(grid, cmap="Greens", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(cols)), [f"{v}\n{o}" for v, o in cols], fontsize=8)
    ax.set_yticks(range(len(keys)), [_label(c, h) for c, h in keys], fontsize=8)
    ax.set_title("Success per view x object (k/n, median completion time)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def completion_boxplots(path: Path, episodes) -> None:
    plt = _plt()
    keys = sorted({(e.controller, e.horizon) for e in episodes})
    data = [[e.completion_time_s for e in episodes if (e.controller, e.horizon) == k and e.completion_time_s is not None] for k in keys]
    fig, ax = plt.subplots(figsize=(1.5 * len(keys) + 2, 3.5))
    ax.boxplot([d if d else [np.nan] for d in data], tick_labels=[_label(*k) for k in keys])
    ax.set_ylabel("completion time of successes (s)\nsimulated + decision compute")
    ax.set_title("Completion time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paths_3d(path: Path, episodes, expert: np.ndarray) -> None:
    plt = _plt()
    fig = plt.figure(figsize=(5, 4.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*expert.T, "k--", label="expert")
    for e in episodes:
        p = np.asarray(e.path)
        ax.plot(*p.T, label=_label(e.controller, e.horizon) + f" ({e.outcome})")
    g = episodes[0].goal
    ax.scatter([g[0]], [g[1]], [g[2]], c="r", marker="*", s=80, label="grasp point")
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
    ax.legend(fontsize=6, loc="upper left")
    ax.set_title(f"End-effector paths: {episodes[0].view}, {episodes[0].obj}, trial 0", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _frame(con, dataset: str, episode: str, step: int, camera: str):
    from transforms.images import decode_rgb

    row = con.execute("SELECT jpeg FROM frames WHERE dataset = ? AND episode_id = ? AND step_id = ? AND camera = ?",
                      [dataset, episode, step, camera]).fetchone()
    return decode_rgb(row[0]) if row else None


def retrieved_strip(path: Path, episode, root: str, version: str) -> None:
    """Each decision's current frame above the stored frame whose actions were replayed."""
    from catalog.duck import connect

    plt = _plt()
    con, _ = connect(root, version)
    try:
        n = len(episode.strip)
        fig, axes = plt.subplots(2, n, figsize=(1.8 * n, 4), squeeze=False)
        for i, (img, nbs) in enumerate(episode.strip):
            axes[0, i].imshow(img)
            axes[0, i].set_title(f"decision {i + 1}", fontsize=7)
            if nbs:
                ds, ep, st, cam = nbs[0]
                f = _frame(con, ds, ep, st, cam)
                if f is not None:
                    axes[1, i].imshow(f)
                axes[1, i].set_title(f"{ds[:18]}\nstep {st}", fontsize=6)
            for a in axes[:, i]:
                a.axis("off")
        fig.suptitle(f"{_label(episode.controller, episode.horizon)}, {episode.view} view: current (top) / retrieved (bottom)", fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
    finally:
        con.close()


def write_report(out_dir: str, doc: dict[str, Any], episodes, root: str, cfg) -> dict[str, str]:
    from runtime.evaluate import expert_path, trial_conditions
    from runtime.sim import PandaScene

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    outcome_matrix(out / "outcome_matrix.png", doc["rows"])
    files["outcome_matrix"] = "outcome_matrix.png"
    completion_boxplots(out / "completion_times.png", episodes)
    files["completion_times"] = "completion_times.png"
    first = [e for e in episodes if e.trial == 0 and e.view == episodes[0].view and e.obj == episodes[0].obj]
    scene = PandaScene(cfg.image_size)
    try:
        expert = expert_path(scene, trial_conditions(cfg.seed, first[0].view, first[0].obj, 0))
    finally:
        scene.close()
    paths_3d(out / "paths_3d.png", first, expert)
    files["paths_3d"] = "paths_3d.png"
    for view in cfg.views:
        ep = next((e for e in episodes if e.view == view and e.controller == "rtcache" and e.strip and e.horizon == max(cfg.horizons)), None)
        if ep is not None:
            name = f"retrieved_{view}.png"
            retrieved_strip(out / name, ep, root, doc["memory_version"])
            files[f"retrieved_{view}"] = name
    (out / "eval.json").write_text(json.dumps(doc, indent=1))
    md = [f"# RT-Cache evaluation ({doc['protocol']}, encoder {doc['encoder']}, seed {doc['seed']})", "",
          f"Memory version {doc['memory_version']}." + (" Tiny random encoder weights: a weak key." if doc.get("tiny_random_weights") else ""),
          "", "| controller | N | view | object | trials | success | median time (s) | near miss | wrong turn | out of ws | deviation (m) |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        if r["object"] == "all":
            o = r["outcomes"]
            md.append(f"| {r['controller']} | {r['horizon']} | {r['view']} | {r['object']} | {r['trials']} | {r['success_rate']:.2f} | "
                      f"{r['median_time_s'] if r['median_time_s'] is not None else '-'} | {o['near_miss']} | {o['wrong_turn']} | "
                      f"{o['out_of_workspace']} | {r['mean_deviation_m']} |")
    if doc.get("nearest_demo_replay"):
        md += ["", "Ceiling of replaying one demo: the share of these trials in which the demo recorded nearest the "
               "placement ends inside the graspable region. No controller that ends where one of the demos ended does better; "
               "beating it takes composing demos into a path none of them took, as re-queries in the wrist view do.",
               "", "| view | trials | nearest-demo replay success |", "|---|---|---|"]
        md += [f"| {r['view']} | {r['trials']} | {r['success_rate']:.2f} |" for r in doc["nearest_demo_replay"] if r["object"] == "all"]
    md += ["", "![outcome matrix](outcome_matrix.png)", "", "![completion times](completion_times.png)", "",
           "![paths](paths_3d.png)", ""] + [f"![{k}]({v})" for k, v in files.items() if k.startswith("retrieved_")]
    (out / "report.md").write_text("\n".join(md) + "\n")
    files["report"] = "report.md"
    return {k: str(out / v) for k, v in files.items()}
