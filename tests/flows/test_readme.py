"""The README's commands run as written: the "A first hour" block line by line, in an empty folder
(what a stranger copies), and every option the command-line synopsis names exists on its command."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

from conftest import run_cli

README = Path(__file__).resolve().parents[2] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def _first_hour_lines() -> list[str]:
    block = re.search(r"```bash\n(.*?)```", _section("A first hour"), re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_the_first_hour_runs_as_written(tmp_path, monkeypatch, prefect_harness):
    monkeypatch.chdir(tmp_path)
    lines = _first_hour_lines()
    assert len(lines) >= 10 and all(line.startswith("rtcache ") for line in lines)
    for line in lines:
        code, out, err = run_cli(shlex.split(line)[1:])
        assert code == 0, (line, err[-1500:])
    # the exported frame finds itself, through the model directory the root remembered
    code, out, err = run_cli(["search", "--image", "frame.png", "--camera", "front", "--root", "mem", "--json"])
    top = json.loads(out)["neighbours"][0]
    assert code == 0 and top["dataset"] == "taco_play" and top["score"] > 0.999, top
    # sim and eval name the object alike; the report's table lists the objects it covers
    code, out, err = run_cli(["sim", "--root", "sim-mem", "--encoder", "pixels", "--view", "wrist", "--object", "mug", "--json"])
    episode = json.loads(out)
    assert code == 0 and episode["object"] == "mug" and "obj" not in episode and "pybullet" not in err
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| objects |" in report and "| mug |" in report


def _synopsis() -> list[list[str]]:
    """The synopsis block's commands, continuation lines joined, comments dropped."""
    section = _section("The command line")
    lines = [line for line in section.splitlines() if line.startswith("    ")]
    commands, current = [], ""
    for line in lines:
        text = line.split("  # ")[0].strip()
        if current.endswith("\\"):
            current = current[:-1] + " " + text
        elif text.startswith("rtcache "):
            if current:
                commands.append(current)
            current = text
        else:
            if current:
                commands.append(current)
            current = ""
    if current:
        commands.append(current)
    return [shlex.split(c.replace("|", " ")) for c in commands]


def test_every_option_the_synopsis_names_exists_on_its_command():
    from flows.cli import build_parser

    parser = build_parser()
    commands = _synopsis()
    assert len(commands) >= 20
    top = parser._subparsers._group_actions[0].choices
    for words in commands:
        options, sub = parser._option_string_actions, None
        rest = words[1:]
        if rest and rest[0] in top:
            sub = top[rest[0]]
            rest = rest[1:]
            nested = [a for a in sub._actions if getattr(a, "choices", None) and isinstance(a.choices, dict)]
            if nested and rest and rest[0] in nested[0].choices:
                sub = nested[0].choices[rest[0]]
                rest = rest[1:]
            options = sub._option_string_actions
        named = [w.strip("[]").split("=")[0] for w in rest if w.strip("[]").startswith("--")]
        unknown = [o for o in named if o not in options]
        assert not unknown, (" ".join(words), unknown)
