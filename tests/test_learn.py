"""The learning path: every lesson, run as docs/learn.md says, against a sim daemon.

The commands are read from the docs (English and Chinese must list the same
ones), each runs with this interpreter, and each must exit 0 and write the
figures the docs show.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, Daemon

DOCS = REPO / "docs"
LESSONS = sorted((REPO / "clients" / "learn").glob("lesson[0-9]*.py"))


def lesson_commands(doc: Path) -> list[str]:
    """The ``python clients/learn/...`` lines of the doc's shell blocks, in order."""
    blocks = re.findall(r"```sh\n(.*?)```", doc.read_text(), flags=re.S)
    return [line.strip() for block in blocks for line in block.splitlines()
            if line.strip().startswith("python clients/learn/")]


def test_both_languages_walk_through_every_lesson_in_order() -> None:
    english = lesson_commands(DOCS / "learn.md")
    assert english == lesson_commands(DOCS / "learn.zh-CN.md")
    assert english == [f"python clients/learn/{path.name}" for path in LESSONS]
    assert len(english) == 7


@pytest.mark.parametrize("command", lesson_commands(DOCS / "learn.md"))
def test_each_lesson_runs_and_writes_the_figures_the_docs_show(
        command: str, sim_daemon: Daemon, tmp_path: Path) -> None:
    env = {**os.environ, "ARMD_CONNECT": sim_daemon.endpoint, "ARMD_ARM": sim_daemon.name,
           "ARMD_FIGURES": str(tmp_path)}
    argv = [sys.executable, *command.split()[1:]]
    result = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    written = [Path(line.split(": ", 1)[1]) for line in result.stdout.splitlines()
               if line.startswith("figure: ")]
    assert all(path.is_file() and path.stat().st_size > 10_000 for path in written)
    lesson = Path(command.split()[1]).stem.split("_")[0]  # lesson1, lesson2...
    shown = set(re.findall(rf"\(learn/({lesson}_\w+\.png)\)", (DOCS / "learn.md").read_text()))
    assert shown == {path.name for path in written}
    for name in shown:
        assert (DOCS / "learn" / name).is_file()
