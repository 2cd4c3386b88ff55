"""A rate the machine cannot keep is said at start-up, not missed in silence."""

from __future__ import annotations

import time
from typing import Any

from armd.loop.controller import RATE_CHECK
from tests.conftest import Recorder, start_daemon


def test_a_rate_too_high_for_the_machine_is_reported() -> None:
    daemon = start_daemon("--backend", "sim", "--rate", "5000")
    try:
        with daemon.arm() as arm:
            recorder = Recorder(arm)
            try:
                deadline = arm.state().t + 10.0
                events: list[dict[str, Any]] = []
                while not events and arm.state().t < deadline:
                    events = [e for e in recorder.snapshot()[1]
                              if e.get("kind") == "loop" and e.get("status") == "overloaded"]
                    time.sleep(0.01)
                states = recorder.snapshot()[0]
            finally:
                recorder.close()
            # said once, RATE_CHECK s after start: a client that came later (a slow start
            # on a busy machine) has missed the event, but not the log line below
            loop = states[0].raw["loop"]
            came_late = (loop["ticks"] + loop["missed"]) / 5000 > RATE_CHECK - 0.2
            assert events or came_late, "no overload event in 10 s"
            for event in events:
                assert "cannot keep 5000 Hz" in event["message"], event
                assert "lower --rate" in event["message"]
    finally:
        code, err = daemon.stop()
    assert code == 0
    assert "cannot keep 5000 Hz" in err


def test_a_rate_the_machine_keeps_says_nothing() -> None:
    daemon = start_daemon("--backend", "mock", "--rate", "100")
    try:
        with daemon.arm() as arm:
            recorder = Recorder(arm)
            try:
                while arm.state().raw["loop"]["ticks"] < 300:  # past the 2 s check
                    pass
                assert not [e for e in recorder.snapshot()[1] if e.get("kind") == "loop"]
            finally:
                recorder.close()
    finally:
        code, err = daemon.stop()
    assert code == 0 and "cannot keep" not in err
