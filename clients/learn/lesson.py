"""What every lesson shares: which arm, where its daemon is, where figures go.

Each lesson takes ``--arm`` (default ``$ARMD_ARM``, else ``desk6``),
``--connect`` (default ``$ARMD_CONNECT``, else the daemon on this machine,
``tcp/127.0.0.1:7447``) and ``--out``, the folder its PNG figures go to
(default ``$ARMD_FIGURES``, else ``figures``).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures go to files: no screen needed

from matplotlib.figure import Figure


def arguments(description: str, parser: argparse.ArgumentParser | None = None
              ) -> argparse.Namespace:
    """The lesson's command line: ``--arm``, ``--connect``, ``--out`` (and its own, if any)."""
    parser = parser or argparse.ArgumentParser()
    parser.description = description
    parser.add_argument("--arm", default=os.environ.get("ARMD_ARM", "desk6"),
                        help="the arm's name (default desk6)")
    parser.add_argument("--connect", default=os.environ.get("ARMD_CONNECT", "tcp/127.0.0.1:7447"),
                        help="zenoh endpoint of its daemon (default tcp/127.0.0.1:7447)")
    parser.add_argument("--out", type=Path, default=Path(os.environ.get("ARMD_FIGURES", "figures")),
                        help="folder for the figures (default ./figures)")
    return parser.parse_args()


def save(figure: Figure, out: Path, name: str) -> Path:
    """Write ``figure`` as ``out/name`` and say where."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    figure.savefig(path, dpi=110)
    print(f"figure: {path}")
    return path
