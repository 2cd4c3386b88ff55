"""Lesson 1: one servo by hand, byte by byte, and then the same through armd.

A hobby servo kit's controller takes five bytes per servo over a serial line:
``FF id pulse_hi pulse_lo checksum``, the pulse width in µs (500 µs at 0°,
1500 µs in the middle, 2500 µs at 180°).  A Feetech STS bus servo (the
SO-101's) takes a longer packet and answers.  We build both by hand, send
them to emulated hardware and read what it got.  Then armd drives the same
controller: a joint angle in radians becomes those five bytes 500 times a
second.

    python clients/learn/lesson1_one_servo.py            # emulated controller and servo
    python clients/learn/lesson1_one_servo.py --port /dev/ttyUSB0   # your PWM controller
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import time

import serial
from lesson import arguments

from armd.bus.emulator import VirtualBus
from armd.bus.pwm_emulator import PwmController
from armd.client import Arm


def pwm_packet(servo_id: int, pulse_us: int) -> bytes:
    """The five bytes that set servo ``servo_id`` to a pulse of ``pulse_us`` µs."""
    high, low = pulse_us >> 8, pulse_us & 0xFF  # the pulse, as two bytes
    checksum = (servo_id + high + low) & 0xFF  # the low byte of the sum
    return bytes([0xFF, servo_id, high, low, checksum])


def sts_packet(servo_id: int, instruction: int, parameters: list[int]) -> bytes:
    """A Feetech STS packet: ``FF FF id length instruction parameters... checksum``."""
    length = len(parameters) + 2  # the instruction and the checksum count too
    body = [servo_id, length, instruction, *parameters]
    checksum = ~sum(body) & 0xFF  # the sum's complement, low byte
    return bytes([0xFF, 0xFF, *body, checksum])


def part1_pwm(port: str | None) -> None:
    """Five bytes to a PWM-serial controller (emulated unless ``port`` names one)."""
    print("== Part 1: a PWM-serial packet ==")
    packet = pwm_packet(0, 1500)
    print(f"servo 0 to 1500 µs (the middle): {packet.hex(' ')}")
    if port is not None:  # real hardware: watch the servo move
        with serial.Serial(port, 115200) as line:
            line.write(packet)
        print(f"sent to {port}")
        return
    with PwmController(range(6)) as controller, serial.Serial(controller.port, 115200) as line:
        line.write(packet)
        line.write(pwm_packet(1, 2000))
        controller.wait_for_packets(2)
        print(f"the emulated controller got: {controller.summary()}")


def part2_sts() -> None:
    """A WRITE and a READ to an emulated STS servo, and its answers."""
    print("\n== Part 2: a Feetech STS packet, and its answer ==")
    goal = 2048 + 512  # ticks: 4096 a turn, 2048 in the middle, so 45° past it
    write = sts_packet(1, 0x03, [42, goal & 0xFF, goal >> 8])  # WRITE goal_position (42)
    read = sts_packet(1, 0x02, [56, 2])  # READ 2 bytes of present_position (56)
    print(f"WRITE goal_position {goal}: {write.hex(' ')}")
    with VirtualBus([1]) as bus, serial.Serial(bus.port, 1_000_000, timeout=0.5) as line:
        line.write(write)
        status = line.read(6)  # FF FF id length error checksum
        print(f"its answer: {status.hex(' ')} (error byte {status[4]}: none)")
        for _ in range(3):
            time.sleep(0.2)
            line.write(read)
            reply = line.read(8)  # FF FF id length error low high checksum
            position = reply[5] | reply[6] << 8
            print(f"READ present_position: {reply.hex(' ')} -> {position} ticks")


def part3_through_armd(port: str | None) -> None:
    """The same controller driven by armd's serial backend: a joint angle becomes a pulse."""
    print("\n== Part 3: the same controller, driven by armd ==")
    with PwmController(range(6)) as controller:
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        daemon = subprocess.Popen(
            [sys.executable, "-m", "armd.cli", "--robot", "desk6", "--backend", "serial",
             "--port", port or controller.port, "--calibration", "nominal",
             "--name", "desk6-lesson1", "--listen", endpoint],
            stderr=subprocess.DEVNULL)
        try:
            with Arm("desk6-lesson1", endpoint, timeout=30) as arm:
                q = arm.state().q
                q[0] = 0.5  # [rad]: the base joint, 28.6°
                arm.move_joints(q, speed=0.5)
                expected = round(1500 + 0.5 * 2000 / math.pi)  # 2000 µs per 180°
                if port is not None:
                    print(f"joint j1 at 0.5 rad: servo 0 is at {expected} µs now")
                    return
                print(f"joint j1 at 0.5 rad: armd sent {controller.pulses()[0]} µs "
                      f"(1500 + 0.5 × 2000/π = {expected})")
                print(f"all channels: {controller.summary()}")
        finally:
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=15)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    """The lesson, part by part."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", help="a real PWM-serial controller (default: an emulated one)")
    args = arguments(__doc__.splitlines()[0], parser)
    os.environ.pop("ARMD_CONNECT", None)  # this lesson starts its own daemon
    part1_pwm(args.port)
    part2_sts()
    part3_through_armd(args.port)


if __name__ == "__main__":
    main()
