"""``armd doctor``: each check against real things (a sim daemon, a pty, the STS emulator)
or fake sysfs/procfs trees, and the command end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from armd import doctor
from armd.bus import calibration as cal
from armd.bus.emulator import VirtualBus
from armd.doctor import Context, Level, Result
from tests.conftest import REPO, Daemon, free_port, start_daemon

SO101_IDS = (1, 2, 3, 4, 5, 6)
SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll",
                "gripper")


def by_name(results: list[Result], name: str) -> Result:
    matches = [r for r in results if r.name == name]
    assert len(matches) == 1, f"{name!r} in {[r.name for r in results]}"
    return matches[0]


def run(*args: str) -> tuple[int, str]:
    lines: list[str] = []
    code = doctor.main(list(args), out=lines.append)
    return code, "\n".join(lines)


@pytest.fixture
def pty_port() -> Iterator[str]:
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave)
    finally:
        os.close(slave)
        os.close(master)


@pytest.fixture
def calibration_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "calibration"
    monkeypatch.setenv("ARMD_CALIBRATION_DIR", str(folder))
    return folder


def so101_calibration(ids: tuple[int, ...] = SO101_IDS, arm: str = "so101") -> cal.Calibration:
    joints = {name: cal.JointCalibration(i, 2048, 1, (500, 3500))
              for name, i in zip(SO101_JOINTS, ids, strict=True)}
    return cal.Calibration(arm, "so101", 4096, joints)


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# -- the daemon ------------------------------------------------------------------------


def test_right_after_the_quick_start(calibration_dir: Path) -> None:
    """``armd`` (all defaults: desk6, sim), then ``armd doctor``: the daemon and no
    calibration to make (only the listen port differs, to be free).

    First in the file: before the module's shared desk6 daemon exists (armd runs
    one daemon per arm name on a machine)."""
    daemon = start_daemon()
    try:
        code, text = run("--json", "--connect", daemon.endpoint, "--timeout", "5")
    finally:
        daemon.stop()
    results = {r["name"]: r for r in json.loads(text)["results"]}
    assert results["robot"]["level"] == "OK" and "desk6" in results["robot"]["finding"]
    assert results["daemon"]["level"] == "OK", results["daemon"]
    assert "backend sim" in results["daemon"]["finding"]
    calibration = results["calibration"]
    assert calibration["level"] == "OK" and "backend sim" in calibration["finding"], calibration
    failed = [r for r in results.values() if r["level"] == "FAIL"]
    assert code == (1 if failed else 0) and "daemon" not in {r["name"] for r in failed}


def test_daemon_answers(sim_daemon: Daemon) -> None:
    results = doctor.check_daemon(Context(robot="desk6", connect=sim_daemon.endpoint,
                                          timeout=5.0))
    daemon = by_name(results, "daemon")
    assert daemon.level is Level.OK, daemon
    assert "robot desk6" in daemon.finding and "backend sim" in daemon.finding
    assert "500 Hz" in daemon.finding
    loop = by_name(results, "loop")
    assert "ticks missed" in loop.finding and loop.level in (Level.OK, Level.WARN)


def test_daemon_of_another_arm_is_named(sim_daemon: Daemon) -> None:
    result, = doctor.check_daemon(Context(robot="so101", connect=sim_daemon.endpoint,
                                          timeout=1.0))
    assert result.level is Level.FAIL
    assert "no armd for arm 'so101'" in result.finding and "desk6" in result.finding
    assert "--arm desk6 --robot desk6" in result.fix


def test_defaults_are_the_daemons() -> None:
    from armd.cli import daemon_parser

    defaults = daemon_parser().parse_args([])
    assert defaults.robot == doctor.DEFAULT_ROBOT
    assert doctor.parser().parse_args([]).connect == "tcp/127.0.0.1:7447"


def test_a_mock_daemon_needs_no_calibration_but_a_named_port_checks_it(
        calibration_dir: Path) -> None:
    ctx = Context(robot="so101", seen={"backend": "mock"})
    result, = doctor.check_calibration(ctx)
    assert result.level is Level.OK and "backend mock" in result.finding
    result, = doctor.check_calibration(Context(robot="so101", port="/dev/ttyACM0",
                                               seen={"backend": "mock"}))
    assert result.level is Level.WARN and "no calibration at" in result.finding
    result, = doctor.check_calibration(Context(robot="so101", seen={"backend": "serial"}))
    assert result.level is Level.WARN


def test_no_daemon_fails_with_the_fix() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code, text = run("--robot", "desk6", "--connect", endpoint)
    assert code == 1
    line, = (x for x in text.splitlines() if x.startswith("FAIL  daemon:"))
    assert f"nothing listens on {endpoint}" in line
    assert "fix: start the daemon: armd --robot desk6" in line
    assert "firewall" in line


def test_json_output_parses() -> None:
    code, text = run("--robot", "desk6", "--connect", f"tcp/127.0.0.1:{free_port()}", "--json")
    document = json.loads(text)
    assert code == 1 and document["ok"] is False
    names = [r["name"] for r in document["results"]]
    assert {"python", "package zenoh", "clock", "robot", "daemon", "calibration"} <= set(names)
    assert all(set(r) == {"name", "level", "finding", "fix"} for r in document["results"])
    assert {r["level"] for r in document["results"]} <= {"OK", "WARN", "FAIL"}


def test_command_end_to_end(sim_daemon: Daemon) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "armd.cli", "doctor", "--robot", "desk6", "--connect",
         sim_daemon.endpoint, "--timeout", "5", "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    document = json.loads(done.stdout)
    results = {r["name"]: r for r in document["results"]}
    assert results["daemon"]["level"] == "OK", results["daemon"]
    failed = [r for r in document["results"] if r["level"] == "FAIL"]
    assert done.returncode == (1 if failed else 0), (failed, done.stderr)


def test_plain_output_is_one_line_per_check() -> None:
    code, text = run("--robot", "desk6", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert code == 1
    lines = text.splitlines()
    assert lines[-1].endswith("WARN") and "checks in" in lines[-1]
    assert all(line.split()[0] in {"OK", "WARN", "FAIL"} for line in lines[:-1])


# -- python, packages, clock, robot ---------------------------------------------------


def test_packages_clock_and_robot() -> None:
    ctx = Context(robot="so101")
    packages = doctor.check_packages(ctx)
    assert [r.name for r in packages] == [f"package {m}" for m, _ in doctor.PACKAGES]
    assert all(r.level is Level.OK for r in packages), packages
    assert "eclipse-zenoh 1." in by_name(packages, "package zenoh").finding
    clock, = doctor.check_clock(ctx)
    assert clock.level is Level.OK and "timerfd works" in clock.finding
    robot, = doctor.check_robot(ctx)
    assert robot.level is Level.OK and "sts bus at 1000000 baud, ids 1..6" in robot.finding


def test_unknown_robot_fails_and_lists_the_known_ones() -> None:
    robot, = doctor.check_robot(Context(robot="no-such-robot"))
    assert robot.level is Level.FAIL and "so101" in robot.fix and "desk6" in robot.fix
    calibration, = doctor.check_calibration(Context(robot="no-such-robot"))
    assert calibration.level is Level.WARN


def test_a_crashing_check_is_a_fail() -> None:
    def check_boom(ctx: Context) -> list[Result]:
        raise RuntimeError("boom")

    results = doctor.run_checks(Context(), [check_boom])
    assert results == [Result("boom", Level.FAIL, "the check crashed: RuntimeError('boom')",
                              "report this as an armd bug")]
    assert doctor.exit_code(results) == 1
    assert doctor.exit_code([Result("x", Level.WARN, "w")]) == 0


# -- serial ports ------------------------------------------------------------------------


def test_pty_port_is_openable(pty_port: str) -> None:
    result, = doctor.check_ports(Context(port=pty_port))
    assert result == Result(f"port {pty_port}", Level.OK,
                            "a pseudo-terminal (the emulator?): this user can open it")


def test_missing_port_fails() -> None:
    result, = doctor.check_ports(Context(port="/dev/ttyNOPE9"))
    assert result.level is Level.FAIL and "no such device" in result.finding


@pytest.mark.parametrize(("ms", "level"), [(16, Level.WARN), (1, Level.OK)])
def test_ftdi_latency_timer(tmp_path: Path, ms: int, level: Level) -> None:
    write(tmp_path / "bus/usb-serial/devices/ttyUSB0/latency_timer", f"{ms}\n")
    result = doctor.check_latency("/dev/ttyUSB0", tmp_path)
    assert result is not None and result.level is level
    assert f"latency timer {ms} ms" in result.finding
    if level is Level.WARN:
        assert "echo 1 | sudo tee /sys/bus/usb-serial/devices/ttyUSB0/latency_timer" in result.fix
        assert 'ATTR{latency_timer}="1"' in result.fix
    assert doctor.check_latency("/dev/ttyACM0", tmp_path) is None  # not an FTDI adapter


def test_latency_through_the_command(tmp_path: Path, pty_port: str) -> None:
    """A port named like an FTDI one (a link to a pty) and a fake sysfs with its timer."""
    link = tmp_path / "ttyUSB0"
    link.symlink_to(pty_port)
    sysfs = tmp_path / "sys"
    write(sysfs / "bus/usb-serial/devices/ttyUSB0/latency_timer", "16\n")
    _, text = run("--json", "--robot", "desk6", "--port", str(link), "--sysfs-root", str(sysfs),
                  "--connect", f"tcp/127.0.0.1:{free_port()}")
    results = {r["name"]: r for r in json.loads(text)["results"]}
    assert results[f"port {link}"]["level"] == "OK"
    assert results[f"latency {link}"]["level"] == "WARN"
    assert "16 ms" in results[f"latency {link}"]["finding"]


def test_udev_link(tmp_path: Path, pty_port: str) -> None:
    (tmp_path / "armd-bus").symlink_to(pty_port)
    result, = doctor.check_udev_link(Context(dev=tmp_path))
    assert result.level is Level.OK and pty_port in result.finding
    (tmp_path / "armd-bus").unlink()
    (tmp_path / "armd-bus").symlink_to(tmp_path / "gone")
    result, = doctor.check_udev_link(Context(dev=tmp_path))
    assert result.level is Level.WARN and "is gone" in result.finding


def test_user_outside_dialout_is_told_to_join(monkeypatch: pytest.MonkeyPatch) -> None:
    if not doctor._group_exists("dialout"):
        pytest.skip("no dialout group here")
    monkeypatch.setattr(os, "geteuid", lambda: 4242)
    monkeypatch.setattr(os, "getgroups", lambda: [])
    result, = doctor.check_serial_group(Context())
    assert result.level is Level.WARN
    assert result.fix.startswith("sudo usermod -aG dialout $USER")


# -- real-time limits ----------------------------------------------------------------------


@pytest.mark.parametrize(("governors", "level"), [
    (["performance", "performance"], Level.OK), (["powersave", "performance"], Level.WARN),
    ([], Level.OK)])
def test_cpu_governor(tmp_path: Path, governors: list[str], level: Level) -> None:
    for i, name in enumerate(governors):
        write(tmp_path / f"devices/system/cpu/cpu{i}/cpufreq/scaling_governor", name + "\n")
    result, = doctor.check_governor(Context(sysfs=tmp_path))
    assert result.level is level, result
    if level is Level.WARN:
        assert "powersave on 1 CPU" in result.finding and "cpupower" in result.fix


@pytest.mark.parametrize(("runtime", "level"), [
    ("950000", Level.OK), ("-1", Level.OK), ("500000", Level.WARN), (None, Level.WARN)])
def test_rt_runtime(tmp_path: Path, runtime: str | None, level: Level) -> None:
    if runtime is not None:
        write(tmp_path / "sys/kernel/sched_rt_runtime_us", runtime + "\n")
    result, = doctor.check_rt_runtime(Context(procfs=tmp_path))
    assert result.level is level, result


def test_rt_checks_never_fail() -> None:
    ctx = Context()
    results = [*doctor.check_rtprio(ctx), *doctor.check_memlock(ctx), *doctor.check_fifo(ctx)]
    assert [r.name for r in results] == ["rtprio", "memlock", "sched_fifo"]
    assert all(r.level is not Level.FAIL for r in results)


# -- calibration ----------------------------------------------------------------------------


def test_calibration_present(calibration_dir: Path) -> None:
    cal.save(so101_calibration(), calibration_dir / "so101.json")
    result, = doctor.check_calibration(Context(robot="so101"))
    assert result.level is Level.OK and "ids match the bus map" in result.finding


def test_calibration_missing_gives_the_calibrate_hint(calibration_dir: Path) -> None:
    result, = doctor.check_calibration(Context(robot="so101", port="/dev/ttyACM3"))
    assert result.level is Level.WARN
    assert str(calibration_dir / "so101.json") in result.finding
    assert "armd calibrate --robot so101 --port /dev/ttyACM3" in result.fix
    assert "--import-lerobot" in result.fix
    given, = doctor.check_calibration(Context(calibration=str(calibration_dir / "x.json")))
    assert given.level is Level.FAIL


def test_calibration_ids_mismatch_names_them(calibration_dir: Path) -> None:
    cal.save(so101_calibration(ids=(2, 1, 3, 4, 5, 6), arm="left"), calibration_dir / "left.json")
    result, = doctor.check_calibration(Context(robot="so101", arm="left"))
    assert result.level is Level.FAIL
    assert "shoulder_pan: id 2, the bus map 1" in result.finding
    assert "shoulder_lift: id 1, the bus map 2" in result.finding
    assert "elbow_flex" not in result.finding
    assert "--name left" in result.fix


def test_calibration_file_given_and_broken(tmp_path: Path) -> None:
    good = tmp_path / "mine.json"
    cal.save(so101_calibration(), good)
    result, = doctor.check_calibration(Context(robot="so101", calibration=str(good)))
    assert result.level is Level.OK
    broken = write(tmp_path / "broken.json", "{not json")
    result, = doctor.check_calibration(Context(robot="so101", calibration=str(broken)))
    assert result.level is Level.FAIL and "cannot read the calibration" in result.finding


def test_calibration_through_the_command(calibration_dir: Path) -> None:
    cal.save(so101_calibration(), calibration_dir / "so101.json")
    _, text = run("--json", "--robot", "so101", "--connect", f"tcp/127.0.0.1:{free_port()}")
    results = {r["name"]: r for r in json.loads(text)["results"]}
    assert results["calibration"]["level"] == "OK"


# -- the bus ----------------------------------------------------------------------------------


def test_scan_against_the_emulator() -> None:
    with VirtualBus(SO101_IDS) as bus:
        result, = doctor.check_scan(Context(robot="so101", port=bus.port))
        assert result.level is Level.OK, result
        assert "ids 1..6 answered at 1000000 baud" in result.finding
        bus.remove(4)
        result, = doctor.check_scan(Context(robot="so101", port=bus.port))
        assert result.level is Level.FAIL and "expects 4 too" in result.finding


def test_scan_of_a_silent_port_fails(pty_port: str) -> None:
    result, = doctor.check_scan(Context(robot="so101", port=pty_port))
    assert result.level is Level.FAIL and "no servo answered" in result.finding


def test_pwm_robots_are_not_scanned() -> None:
    result, = doctor.check_scan(Context(robot="desk6", port="/dev/null"))
    assert result.level is Level.OK and "cannot answer" in result.finding


def test_port_held_by_another_process_is_named(pty_port: str) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", "import os, sys, time\n"
         "fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)\nprint('open', flush=True)\n"
         "time.sleep(60)", pty_port], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "open\n"
        results = doctor.check_ports(Context(port=pty_port))
        busy = by_name(results, f"in use {pty_port}")
        assert busy.level is Level.WARN and f"(pid {holder.pid})" in busy.finding
        scanned, = doctor.check_scan(Context(robot="so101", port=pty_port))
        assert scanned.level is Level.WARN and "not scanned" in scanned.finding
    finally:
        holder.kill()
        holder.wait()
    assert doctor.port_users(pty_port, Path("/proc")) == []


def test_port_grabbers(tmp_path: Path) -> None:
    assert doctor.check_port_grabbers(Context(procfs=tmp_path)) == []
    write(tmp_path / "123/comm", "brltty\n")
    write(tmp_path / "456/comm", "ModemManager\n")
    results = doctor.check_port_grabbers(Context(procfs=tmp_path))
    assert [(r.name, r.level) for r in results] == [("brltty", Level.WARN),
                                                    ("ModemManager", Level.WARN)]
    assert "apt remove brltty" in results[0].fix


def test_scan_through_the_command(calibration_dir: Path) -> None:
    cal.save(so101_calibration(), calibration_dir / "so101.json")
    with VirtualBus(SO101_IDS) as bus:
        port = bus.port
        _, text = run("--json", "--robot", "so101", "--scan", "--port", port,
                      "--connect", f"tcp/127.0.0.1:{free_port()}")
    results = {r["name"]: r for r in json.loads(text)["results"]}
    assert results[f"scan {port}"]["level"] == "OK"
    assert results[f"port {port}"]["level"] == "OK"
    assert results["calibration"]["level"] == "OK"
