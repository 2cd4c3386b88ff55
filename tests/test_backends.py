"""Backends behind the one interface: simulated time, servo-like tracking, ideal tracking."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from armd.backends import make_backend
from armd.backends.sim import MAX_CATCH_UP, SimBackend
from armd.errors import BackendError, ConfigError
from armd.robot import load_robot

ROBOT = load_robot("desk6")
HOME = np.array(ROBOT.home)


def test_sim_advances_exactly_the_time_that_passed() -> None:
    async def run() -> None:
        sim = SimBackend(ROBOT)
        await sim.connect()
        t0 = 1000.0  # loop time is monotonic seconds; the sim keeps its own origin
        await sim.read(t0)
        assert sim.sim_time == pytest.approx(0.0)
        await sim.read(t0 + 0.002)  # one 500 Hz tick = two 1 ms physics steps
        assert sim.sim_time == pytest.approx(0.002)
        await sim.read(t0 + 0.012)  # a late tick catches up, nothing is lost
        assert sim.sim_time == pytest.approx(0.012)
        await sim.read(t0 + 10.0)  # a process pause: catch up at most MAX_CATCH_UP
        assert sim.sim_time == pytest.approx(0.012 + MAX_CATCH_UP)
        assert sim.skipped_time == pytest.approx(10.0 - 0.012 - MAX_CATCH_UP)

    asyncio.run(run())


def test_sim_servos_track_with_finite_speed() -> None:
    async def run() -> None:
        sim = SimBackend(ROBOT)
        start = await sim.connect()
        np.testing.assert_allclose(start.q, HOME)
        target = HOME + np.array([0.5, -0.4, 0.4, 0.5, -0.5, 0.5])
        await sim.write(target, np.zeros(6))  # a step: a real servo cannot follow it at once
        t = 0.0
        await sim.read(t)
        after_tick = await sim.read(t + 0.002)
        assert np.all(np.abs(after_tick.q - HOME) < 0.05)
        peak_speed = 0.0
        for k in range(2, 1500):
            state = await sim.read(t + 0.002 * k)
            peak_speed = max(peak_speed, float(np.max(np.abs(state.dq))))
        assert np.max(np.abs(state.q - target)) < ROBOT.goal_tolerance  # it gets there
        assert peak_speed < 15.0  # at a servo's speed, not instantly [rad/s]

    asyncio.run(run())


def test_sim_holds_its_pose_against_gravity() -> None:
    async def run() -> None:
        sim = SimBackend(ROBOT)
        await sim.connect()
        for k in range(1000):
            state = await sim.read(0.002 * k)
        assert np.max(np.abs(state.q - HOME)) < ROBOT.goal_tolerance / 2

    asyncio.run(run())


def test_sim_starts_where_it_is_told() -> None:
    async def run() -> None:
        start = [0.3, 0.9, -1.1, 0.5, -0.4, 0.2]
        sim = make_backend("sim", ROBOT, initial_q=start)
        state = await sim.connect()
        np.testing.assert_allclose(state.q, start)

    asyncio.run(run())


def test_mock_tracks_ideally() -> None:
    async def run() -> None:
        mock = make_backend("mock", ROBOT)
        await mock.connect()
        target = HOME + 0.1
        await mock.write(target, np.ones(6))
        state = await mock.read(0.0)
        np.testing.assert_array_equal(state.q, target)
        mock.stop()
        assert np.all((await mock.read(0.0)).dq == 0)

    asyncio.run(run())


def test_unknown_backend_and_viewer_without_display_are_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with pytest.raises(ConfigError, match="valid backends: sim, mock"):
        make_backend("ros", ROBOT)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    sim = make_backend("sim", ROBOT, viewer=True)
    with pytest.raises(ConfigError, match="needs a display"):
        asyncio.run(sim.connect())


def test_sim_divergence_is_a_backend_error_not_a_jump() -> None:
    async def run() -> None:
        sim = SimBackend(ROBOT)
        await sim.connect()
        await sim.read(0.0)
        await sim.read(0.002)
        sim.data.qvel[:] = 1e30  # blow the simulation up
        with pytest.raises(BackendError, match="diverged"):
            await sim.read(0.004)
        state = await sim.read(0.006)  # MuJoCo reset it; reading goes on
        assert np.all(np.isfinite(state.q))

    asyncio.run(run())
