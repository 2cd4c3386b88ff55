"""A rate the machine cannot keep is said at start-up, not missed in silence."""

from __future__ import annotations

from tests.conftest import Recorder, start_daemon


def test_a_rate_too_high_for_the_machine_is_reported() -> None:
    daemon = start_daemon("--backend", "sim", "--rate", "5000")
    try:
        with daemon.arm() as arm:
            recorder = Recorder(arm)
            try:
                deadline = arm.state().t + 10.0
                events = []
                while not events:
                    state = arm.state()
                    assert state.t < deadline, "no overload event in 10 s"
                    events = [e for e in recorder.snapshot()[1]
                              if e.get("kind") == "loop" and e.get("status") == "overloaded"]
            finally:
                recorder.close()
            assert "cannot keep 5000 Hz" in events[0]["message"], events[0]
            assert "lower --rate" in events[0]["message"]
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
