"""A plain install works: the wheel carries the robots and the service files, and runs.

The path a user takes with ``pip install .`` or the wheel (docs/service.md
installs that way): build the wheel, install it in a fresh virtual
environment, start ``armd --robot so101 --backend mock`` from a temporary
directory, far from the checkout, and ask it for ``info``.  The fresh
environment gets the third-party dependencies from this one's site-packages
(added as a site dir by a ``.pth`` file; the wheel's ``armd`` comes first on
the path, which the test checks), so the test needs no network beyond
building the wheel.
"""

from __future__ import annotations

import os
import site
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from armd.client import Arm, NotConnected
from tests.conftest import _STARTED, REPO, free_port


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(out), str(REPO)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    (path,) = out.glob("armd-*.whl")
    return path


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed; returns its ``bin`` folder."""
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    ours = next(Path(p) for p in site.getsitepackages() if Path(p).is_dir())
    fresh = Path(subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True).stdout.strip())
    # a site dir, so that its own .pth files (pin's cmeel prefix) count; this checkout's
    # editable install comes after the wheel's armd on the path, which the test checks
    (fresh / "dependencies.pth").write_text(f"import site; site.addsitedir({str(ours)!r})\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                              "--no-deps", "-q", str(wheel)], capture_output=True, text=True,
                             timeout=300)
    assert install.returncode == 0, install.stderr
    return venv / "bin"


def test_the_wheel_carries_every_package_the_robots_and_the_service_files(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = {str(p.parent.relative_to(REPO)) for p in (REPO / "armd").rglob("__init__.py")}
    for package in packages:
        assert f"{package}/__init__.py" in names, f"{package} is not in the wheel"
    for folder, installed_as in (("robots", "armd/robots"), ("systemd", "armd/systemd")):
        for file in (REPO / folder).rglob("*"):
            if file.is_file() and not file.name.startswith("."):  # not a local cache
                name = f"{installed_as}/{file.relative_to(REPO / folder)}"
                assert name in names, f"{name} is not in the wheel"


@pytest.fixture
def daemon_from_the_wheel(installed: Path, tmp_path: Path) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ARMD_ROBOT_PATH")}
    process = subprocess.Popen(
        [str(installed / "armd"), "--robot", "so101", "--backend", "mock", "--listen", endpoint],
        cwd=tmp_path, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _STARTED.append(process)
    try:
        yield endpoint
    finally:
        process.terminate()
        _, err = process.communicate(timeout=20)
        assert process.returncode == 0, err


def test_the_installed_daemon_finds_its_robots_outside_the_checkout(
        installed: Path, daemon_from_the_wheel: str) -> None:
    where = subprocess.run([str(installed / "python"), "-c",
                            "import armd.robot as r; print(r.BUILTIN_ROBOTS)"],
                           capture_output=True, text=True, check=True, cwd="/").stdout.strip()
    assert Path(where).is_relative_to(installed.parent), where  # the installed copy
    deadline = time.monotonic() + 30
    while True:
        try:
            with Arm("so101", daemon_from_the_wheel, timeout=2.0) as arm:
                info = arm.info()
            break
        except NotConnected:
            assert time.monotonic() < deadline, "the installed daemon never answered"
            time.sleep(0.2)
    assert info["robot"] == "so101" and info["backend"] == "mock"
    assert len(info["joints"]) == 6
