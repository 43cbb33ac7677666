"""Every ``lidartouch`` command line that README.md and the pages of docs/ write (in their tables, their
examples and their prose) parses as written; the negative offset lists they show work in a real build."""

from __future__ import annotations

import itertools
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import README_POSE_BUILD

from api.cli.main import COMMANDS, parse_args
from geoservice.poses.cache import PoseCache

REPO = Path(__file__).resolve().parents[1]
# README.md and every page it links to in docs/.
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
TEXT = "\n".join(p.read_text() for p in PAGES)

ACTIONS = ("build", "export", "eval")  # of ``lidartouch poses``
# Values for the placeholders of the synopses (numbers where the option takes one).
NUMBERS = {"N": "2", "H": "64", "W": "192", "K": "2", "S": "1", "P": "8000"}


def _code_lines() -> list[str]:
    """Lines of the fenced code blocks, with backslash continuations joined and comments dropped."""
    lines, joined = [], ""
    for block in re.findall(r"```[a-z]*\n(.*?)```", TEXT, flags=re.S):
        for line in block.splitlines():
            joined += line.rstrip("\\").strip() + " "
            if not line.rstrip().endswith("\\"):
                lines.append(re.sub(r"(^|\s+)#.*$", "", joined).strip())
                joined = ""
    return lines


def _spans() -> list[str]:
    """The inline code spans outside the code blocks (table cells and prose); a table's escaped pipe
    is the ``|`` of a choice."""
    text = re.sub(r"```.*?```", "", TEXT, flags=re.S)
    return [span.replace("\\|", "|") for span in re.findall(r"`([^`\n]+)`", text)]


def _command(text: str) -> list[str] | None:
    """The words after ``lidartouch`` (or ``.../bin/lidartouch``) when a sub-command follows it."""
    words = shlex.split(text)
    for i, w in enumerate(words):
        if (w == "lidartouch" or w.endswith("/lidartouch")) and i + 1 < len(words) and words[i + 1] in COMMANDS:
            return words[i + 1:]
    return None


def _expand(words: list[str]) -> list[list[str]]:
    """Concrete command lines of a synopsis: optional groups included, "..." dropped, placeholders
    filled, and one line for every alternative of an ``a|b|c`` choice."""
    flat: list[str] = []
    for w in (w.strip("[]") for w in words):
        if w == "...":
            if flat and flat[-1].startswith("--"):  # "[--drive ...]": the option again
                flat.pop()
        elif w:
            flat.append(w)
    filled = [[NUMBERS.get(w, "x")] if re.fullmatch(r"[A-Z]+(\.[a-z]+)?", w) else w.split("|") for w in flat]
    base = [choices[0] for choices in filled]
    out = [base]
    for i, choices in enumerate(filled):
        out += [[*base[:i], c, *base[i + 1:]] for c in choices[1:]]
    return out


def documented_command_lines() -> list[list[str]]:
    """Every command line of the README; a span that only names a command ("`lidartouch train` trains
    ...") is prose, not a command line."""
    found = [c for c in map(_command, _code_lines() + _spans()) if c and not set(c) <= {*COMMANDS, *ACTIONS}]
    lines = list(itertools.chain.from_iterable(_expand(c) for c in found))
    return [list(x) for x in dict.fromkeys(tuple(x) for x in lines)]


LINES = documented_command_lines()


def test_the_readme_documents_every_command() -> None:
    assert {line[0] for line in LINES} == set(COMMANDS)
    assert len(LINES) > 20
    builds = [" ".join(line) for line in LINES if line[:2] == ["poses", "build"]]
    assert any("--offsets -1,1" in b and "--graph-offsets -2,2" in b for b in builds), builds


@pytest.mark.parametrize("argv", LINES, ids=" ".join)
def test_a_documented_command_line_parses(argv: list[str]) -> None:
    try:
        args = parse_args(argv)
    except SystemExit as exc:
        if exc.code == 0 and "--help" in argv:
            return
        pytest.fail(f"lidartouch {' '.join(argv)}: the parser refused it (exit {exc.code})")
    assert args.command == argv[0] and callable(args.func)
    if "--offsets" in argv:
        assert args.offsets == tuple(int(v) for v in argv[argv.index("--offsets") + 1].split(","))


@pytest.mark.parametrize("argv", [["--offsets", "-1,1"], ["--offsets=-1,1"], ["--offsets", "-2,-1,1,2"],
                                  ["--offsets", "-1"], ["--graph-offsets", "-2,2"], ["--graph-offsets=-3,3"]])
def test_negative_offset_lists_parse_both_ways(argv: list[str]) -> None:
    args = parse_args(["poses", "build", "--drive", "d", "--cache", "c", *argv])
    flag, value = argv[0].split("=") if "=" in argv[0] else argv
    assert getattr(args, flag[2:].replace("-", "_")) == tuple(int(v) for v in value.split(","))


def test_a_bad_offset_list_is_an_argparse_error(capsys) -> None:
    with pytest.raises(SystemExit) as err:
        parse_args(["poses", "build", "--drive", "d", "--cache", "c", "--offsets", "-1,x"])
    assert err.value.code == 2 and "expected comma-separated integers" in capsys.readouterr().err


def _lidartouch(*args) -> subprocess.CompletedProcess:
    exe = shutil.which("lidartouch") or os.path.join(os.path.dirname(sys.executable), "lidartouch")
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=900)


def _offsets(cache: Path, requested_only: bool) -> set[int]:
    with PoseCache(cache) as c:
        return {p.source - p.target for _, p in c.poses(None, "pnp", requested_only=requested_only)}


def test_negative_offsets_in_a_real_build_of_a_small_drive(synth_root, tmp_path) -> None:
    cache = tmp_path / "poses.sqlite"
    r = _lidartouch("poses", "build", "--drive", synth_root, "--cache", cache, "--offsets", "-1,1",
                    "--graph-offsets", "-2,2", "--workers", "1", "-q")
    assert r.returncode == 0, r.stderr
    assert _offsets(cache, requested_only=True) == {-1, 1}
    assert _offsets(cache, requested_only=False) == {-2, -1, 1, 2}
    with PoseCache(cache) as c:
        assert c.params["offsets"] == [-1, 1] and c.params["graph_offsets"] == [-2, 2]
        assert len(c.poses(None, "smoothed")) == 8     # targets 1..4 of 6 frames, both neighbours


def test_the_readme_pose_build_on_the_real_drive(real_pose_build) -> None:
    """The session's pose cache of the real drive is README.md's command line run as written (the
    console script: tests/conftest.py), which this checks."""
    builds = [line for line in LINES if line[:2] == ["poses", "build"]]
    assert any(" ".join(README_POSE_BUILD) in " ".join(b) for b in builds)
    assert real_pose_build.returncode == 0, real_pose_build.stderr
    cache = real_pose_build.path
    assert _offsets(cache, requested_only=False) == {-2, -1, 1, 2}
    with PoseCache(cache) as c:
        smoothed = c.poses(None, "smoothed")
        assert len(smoothed) == 98 and all(p.usable for _, p in smoothed)
