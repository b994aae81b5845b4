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


def _rate(row: dict) -> str:
    return f"{row['success_rate']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]"


def _label(controller: str, horizon: int) -> str:
    return {"rtcache": f"RT-Cache N={horizon}", "br": f"BR N={horizon}"}.get(controller, "VINN")


def outcome_matrix(path: Path, rows: list[dict]) -> None:
    plt = _plt()
    cells = [row for row in rows if row["view"] != "all" and row["object"] != "all"]
    keys = sorted({(row["controller"], row["horizon"]) for row in cells})
    cols = sorted({(row["view"], row["object"]) for row in cells})
    grid = np.full((len(keys), len(cols)), np.nan)
    fig, ax = plt.subplots(figsize=(1.3 * len(cols) + 2, 0.8 * len(keys) + 1.5))
    for row in cells:
        i, j = keys.index((row["controller"], row["horizon"])), cols.index((row["view"], row["object"]))
        grid[i, j] = row["success_rate"]
        wins = row["outcomes"]["success"]
        low, high = row["ci95"]
        time_label = f"\n{row['median_time_s']:.2f}s" if row["median_time_s"] is not None else ""
        ax.text(j, i, f"{wins}/{row['trials']}\n[{low:.2f}, {high:.2f}]{time_label}", ha="center", va="center", fontsize=7)
    ax.imshow(grid, cmap="Greens", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(cols)), [f"{v}\n{o}" for v, o in cols], fontsize=8)
    ax.set_yticks(range(len(keys)), [_label(c, h) for c, h in keys], fontsize=8)
    ax.set_title("Success per view x object (k/n, 95% Wilson interval, median completion time)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def success_rates(path: Path, rows: list[dict], ceiling: list[dict]) -> None:
    """Success per view (and overall) for each controller, with 95% Wilson intervals as error bars."""
    plt = _plt()
    totals = [row for row in rows if row["object"] == "all"]
    keys = sorted({(row["controller"], row["horizon"]) for row in totals})
    views = list(dict.fromkeys(row["view"] for row in totals))
    series = [
        (
            _label(*key),
            [next((r for r in totals if (r["controller"], r["horizon"]) == key and r["view"] == v), None) for v in views],
        )
        for key in keys
    ]
    if ceiling:
        series.append(
            ("nearest-demo ceiling", [next((r for r in ceiling if r["object"] == "all" and r["view"] == v), None) for v in views])
        )
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(1.6 * len(views) + 2.5, 3.5))
    for s, (label, cells) in enumerate(series):
        xs = [i + (s - (len(series) - 1) / 2) * width for i, cell in enumerate(cells) if cell]
        rates = [cell["success_rate"] for cell in cells if cell]
        below = [cell["success_rate"] - cell["ci95"][0] for cell in cells if cell]
        above = [cell["ci95"][1] - cell["success_rate"] for cell in cells if cell]
        ax.bar(xs, rates, width, yerr=[below, above], capsize=3, label=label)
    ax.set_xticks(range(len(views)), views)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("Success per view")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def completion_boxplots(path: Path, episodes) -> None:
    plt = _plt()
    keys = sorted({(e.controller, e.horizon) for e in episodes})
    data = [
        [e.completion_time_s for e in episodes if (e.controller, e.horizon) == k and e.completion_time_s is not None]
        for k in keys
    ]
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
    for episode in episodes:
        points = np.asarray(episode.path)
        ax.plot(*points.T, label=_label(episode.controller, episode.horizon) + f" ({episode.outcome})")
    goal_point = episodes[0].goal
    ax.scatter([goal_point[0]], [goal_point[1]], [goal_point[2]], c="r", marker="*", s=80, label="grasp point")
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
    ax.legend(fontsize=6, loc="upper left")
    ax.set_title(f"End-effector paths: {episodes[0].view}, {episodes[0].obj}, trial 0", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _frame(con, dataset: str, episode: str, step: int, camera: str):
    from transforms.images import decode_rgb

    row = con.execute(
        "SELECT jpeg FROM frames WHERE dataset = ? AND episode_id = ? AND step_id = ? AND camera = ?",
        [dataset, episode, step, camera],
    ).fetchone()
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
                replayed = nbs[0]
                stored = _frame(con, replayed.dataset, replayed.episode_id, replayed.step_id, replayed.camera)
                if stored is not None:
                    axes[1, i].imshow(stored)
                ranking = f"image {replayed.image_score:.3f}"
                if replayed.state_distance_m is not None:
                    ranking += f"\nstate {100 * replayed.state_distance_m:.1f} cm"
                axes[1, i].set_title(f"{replayed.dataset[:18]} step {replayed.step_id}\n{ranking}", fontsize=6)
            for cell_axis in axes[:, i]:
                cell_axis.axis("off")
        fig.suptitle(
            f"{_label(episode.controller, episode.horizon)}, {episode.view} view: current (top) / retrieved (bottom)", fontsize=8
        )
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
    finally:
        con.close()


def _verdict(overlaps: bool) -> str:
    return "overlap: not separated by these trials" if overlaps else "do not overlap"


def _comparison_table(comparisons: list[dict]) -> list[str]:
    """RT-Cache's best horizon against each baseline that ran, per view, with the intervals' verdict."""
    baselines = [(b, label) for b, label in (("vinn", "VINN"), ("br", "BR")) if any(b in c for c in comparisons)]
    head = " | ".join(f"{label} | intervals" for _, label in baselines)
    lines = ["", "RT-Cache (its best horizon) against the baselines, per view:", "", f"| view | RT-Cache | {head} |"]
    lines.append("|---|---|" + "---|---|" * len(baselines))
    for c in comparisons:
        cells = [
            f"{c['view']}",
            f"N {c['rtcache_horizon']}: {c['rtcache']:.2f} [{c['rtcache_ci95'][0]:.2f}, {c['rtcache_ci95'][1]:.2f}]",
        ]
        for b, _ in baselines:
            if b not in c:
                cells += ["-", "-"]
                continue
            horizon = f"N {c['br_horizon']}: " if b == "br" else ""
            low, high = c[f"{b}_ci95"]
            cells += [
                f"{horizon}{c[b]:.2f} [{low:.2f}, {high:.2f}]",
                _verdict(c["intervals_overlap" if b == "vinn" else "br_intervals_overlap"]),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _budget_table(budget: list[dict]) -> list[str]:
    """The paper's compute and storage budget, measured (flows/evaluation/grid.py `budget`)."""
    lines = [
        "",
        "Compute and storage budget (measured; the frozen image encoder is shared by every controller):",
        "",
        "| controller | gradient updates | training wall time (s) | learned parameters | bytes on disk | decision compute (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for b in budget:
        cached = " (cached)" if b.get("cached") else ""
        lines.append(
            f"| {b['controller']} | {b['gradient_updates']} | {b['train_wall_s']}{cached} | {b['parameters']} | "
            f"{b['bytes_on_disk']} | {b['decision_ms']} |"
        )
    return lines


def write_report(out_dir: str, doc: dict[str, Any], episodes, root: str, cfg) -> dict[str, str]:
    from sim.conditions import trial_conditions
    from sim.rollout import expert_path
    from sim.scene import PandaScene

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    outcome_matrix(out / "outcome_matrix.png", doc["rows"])
    files["outcome_matrix"] = "outcome_matrix.png"
    success_rates(out / "success_rates.png", doc["rows"], doc.get("nearest_demo_replay", []))
    files["success_rates"] = "success_rates.png"
    completion_boxplots(out / "completion_times.png", episodes)
    files["completion_times"] = "completion_times.png"
    first = [e for e in episodes if e.trial == 0 and e.view == episodes[0].view and e.obj == episodes[0].obj]
    scene = PandaScene(cfg.image_size)
    try:
        expert = expert_path(scene, trial_conditions(cfg.seed, first[0].view, first[0].obj, 0, cfg.placement))
    finally:
        scene.close()
    paths_3d(out / "paths_3d.png", first, expert)
    files["paths_3d"] = "paths_3d.png"
    for view in cfg.views:
        episode = next(
            (e for e in episodes if e.view == view and e.controller == "rtcache" and e.strip and e.horizon == max(cfg.horizons)),
            None,
        )
        if episode is not None:
            name = f"retrieved_{view}.png"
            retrieved_strip(out / name, episode, root, doc["memory_version"])
            files[f"retrieved_{view}"] = name
    (out / "eval.json").write_text(json.dumps(doc, indent=1))
    markdown = [
        f"# RT-Cache evaluation ({doc['protocol']}, encoder {doc['encoder']}, key {doc['config']['key']}, seed {doc['seed']})",
        "",
        f"Memory version {doc['memory_version']}."
        + (" Tiny random encoder weights: a weak key." if doc.get("tiny_random_weights") else ""),
        "Success rates carry their 95% Wilson interval.",
        "",
        "| controller | N | view | objects | trials | success [95% CI] | median time (s) | near miss | wrong turn | out of ws | abstained | deviation (m) | ended at a demo's goal |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    objects = ", ".join(sorted({row["object"] for row in doc["rows"] if row["object"] != "all"})) or "all"
    for row in doc["rows"]:
        if row["object"] == "all":  # a view's row over every object (the per-object cells are in success_rates.png)
            outcomes = row["outcomes"]
            markdown.append(
                f"| {row['controller']} | {row['horizon']} | {row['view']} | {objects} | {row['trials']} | {_rate(row)} | "
                f"{row['median_time_s'] if row['median_time_s'] is not None else '-'} | {outcomes['near_miss']} | {outcomes['wrong_turn']} | "
                f"{outcomes['out_of_workspace']} | {outcomes['abstained']} | {row['mean_deviation_m']} | {row['ended_at_a_demo_goal']} |"
            )
    if doc.get("nearest_demo_replay"):
        markdown += [
            "",
            "Ceiling of replaying one demo: the share of these trials in which the demo recorded nearest the "
            "placement ends inside the graspable region. No controller that ends where one of the demos ended does better; "
            "beating it takes composing demos into a path none of them took, as re-queries in the wrist view do.",
            "",
            "| view | trials | nearest-demo replay success [95% CI] |",
            "|---|---|---|",
        ]
        markdown += [
            f"| {row['view']} | {row['trials']} | {_rate(row)} |" for row in doc["nearest_demo_replay"] if row["object"] == "all"
        ]
    if doc.get("comparisons"):
        markdown += _comparison_table(doc["comparisons"])
    if doc.get("budget"):
        markdown += _budget_table(doc["budget"])
    markdown += [
        "",
        "![success rates](success_rates.png)",
        "",
        "![outcome matrix](outcome_matrix.png)",
        "",
        "![completion times](completion_times.png)",
        "",
        "![paths](paths_3d.png)",
        "",
    ] + [f"![{k}]({v})" for k, v in files.items() if k.startswith("retrieved_")]
    (out / "report.md").write_text("\n".join(markdown) + "\n")
    files["report"] = "report.md"
    return {k: str(out / v) for k, v in files.items()}
