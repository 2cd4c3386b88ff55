"""What a browser tab is to ``armd view``: its websocket, the messages it gets, and its inputs.

A browser's slider, button and gizmo send viser's client messages over the
page's websocket; :class:`Page` sends the very same messages, so the view's
handles see what a person's clicks and drags produce.  It also keeps what
the view sent: the GUI elements by label, the scene nodes' properties.  And
:func:`screenshot` has a headless Chromium load the page and render it.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import viser
import websockets.sync.client
import zstandard

#: Chromium's flags for a closed machine (no background network, no GPU, as root).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync")


class Page:
    """One connected page of the view at ``port``.

    Attributes:
        gui: each GUI element's latest message fields, by label (``uuid``, ``value``, props).
        nodes: each scene node's latest properties, by name.
        markdown: the latest text of the panel.
    """

    def __init__(self, port: int) -> None:
        self._socket = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None)
        self._lock = threading.Condition()
        self.gui: dict[str, dict[str, Any]] = {}
        self._labels: dict[str, str] = {}  # uuid -> label
        self.nodes: dict[str, dict[str, Any]] = {}
        self.markdown = ""
        self._closed = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        # a browser's first word: its camera (viser counts a client as connected from then on)
        self._send({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
                    "position": [1.0, -1.0, 1.0], "fov": 1.3, "near": 0.01, "far": 100.0,
                    "image_height": 700, "image_width": 1000, "look_at": [0.0, 0.0, 0.0],
                    "up_direction": [0.0, 0.0, 1.0]})

    # -- inputs, as a browser sends them ---------------------------------------------

    def set(self, label: str, value: Any) -> None:
        """Move the slider (or pick the option) ``label`` to ``value``."""
        self._send({"type": "GuiUpdateMessage", "uuid": self.gui[label]["uuid"],
                    "updates": {"value": value}})

    def click(self, label: str) -> None:
        """Click the button ``label``."""
        self.set(label, True)

    def drag(self, name: str, steps: list[tuple[np.ndarray, np.ndarray]],
             pause: float = 0.05) -> None:
        """Drag the gizmo ``name`` through poses (position [m], wxyz), then let it go."""
        self._send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        for position, wxyz in steps:
            self._send({"type": "TransformControlsUpdateMessage", "name": name,
                        "wxyz": [float(x) for x in wxyz],
                        "position": [float(x) for x in position], "owner": ""})
            time.sleep(pause)
        self._send({"type": "TransformControlsDragEndMessage", "name": name, "owner": ""})

    # -- what the view sent ----------------------------------------------------------

    def wait_for(self, check: Callable[[Page], bool], timeout: float = 15.0,
                 what: str = "the view") -> None:
        """Until ``check(self)`` holds, or fail saying ``what`` was awaited."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not check(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what}; panel: {self.markdown!r}")
                self._lock.wait(min(left, 0.2))

    def close(self) -> None:
        self._closed = True
        self._socket.close()
        self._reader.join(timeout=5)

    def _send(self, message: dict[str, Any]) -> None:
        self._socket.send(msgspec.msgpack.encode(message))

    def _read(self) -> None:
        decompressor = zstandard.ZstdDecompressor()
        while not self._closed:
            try:
                raw = self._socket.recv(timeout=0.5)
            except TimeoutError:
                continue
            except websockets.exceptions.ConnectionClosed:
                return
            assert isinstance(raw, bytes)
            size, packed = (int.from_bytes(raw[k:k + 8], "little") for k in (0, 8))
            window = msgspec.msgpack.decode(
                decompressor.decompress(raw[16:16 + packed], max_output_size=size))
            with self._lock:
                for message in window["messages"]:
                    self._take(message)
                self._lock.notify_all()

    def _take(self, message: dict[str, Any]) -> None:
        kind = message["type"]
        if kind.startswith("Gui") and "props" in message and "label" in message["props"]:
            label = message["props"]["label"]
            self.gui[label] = {**message["props"], "uuid": message["uuid"],
                               "value": message.get("value")}
            self._labels[message["uuid"]] = label
        elif kind == "GuiMarkdownMessage":
            self.markdown = message["props"]["_markdown"]
        elif kind == "GuiUpdateMessage":
            updates = message["updates"]
            if "_markdown" in updates:
                self.markdown = updates["_markdown"]
            label = self._labels.get(message["uuid"])
            if label is not None:
                self.gui[label].update(updates)
        elif kind == "SceneNodeUpdateMessage":
            self.nodes.setdefault(message["name"], {}).update(message["updates"])
        elif kind in ("SetPositionMessage", "SetOrientationMessage"):
            field = "position" if kind == "SetPositionMessage" else "wxyz"
            self.nodes.setdefault(message["name"], {})[field] = message[field]
        elif kind == "RemoveSceneNodeMessage":
            for name in [n for n in self.nodes if n == message["name"]
                         or n.startswith(message["name"] + "/")]:
                del self.nodes[name]
        elif kind == "SetSceneNodeVisibilityMessage":
            self.nodes.setdefault(message["name"], {})["visible"] = message["visible"]
        elif "props" in message and "name" in message:
            self.nodes[message["name"]] = {**message["props"], "visible": True}


#: A screenshot's tries, and the time each may take [s] (within the tests' 120 s).
SHOT_ATTEMPTS, SHOT_TIMEOUT = 2, 45.0


def screenshot(url: str, path: Path, profile: Path, size: tuple[int, int] = (1000, 700),
               settle_ms: int = 6000) -> np.ndarray:
    """Load ``url`` in headless Chromium and return its rendering as RGB (height, width, 3).

    Args:
        url: the page.
        path: where Chromium writes the PNG.
        profile: an empty folder for Chromium's profile.
        size: the window (width, height) [px].
        settle_ms: page time allowed to connect and draw before the shot [ms].
    """
    from PIL import Image

    for attempt in range(SHOT_ATTEMPTS):  # headless Chromium now and then hangs on a busy VM
        try:
            subprocess.run(["chromium", *CHROMIUM_FLAGS,
                            f"--user-data-dir={profile / str(attempt)}",
                            f"--window-size={size[0]},{size[1]}",
                            f"--virtual-time-budget={settle_ms}", f"--screenshot={path}", url],
                           check=True, capture_output=True, timeout=SHOT_TIMEOUT)
            break
        except subprocess.TimeoutExpired:
            if attempt + 1 == SHOT_ATTEMPTS:
                raise
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))
