"""Keyboard teleoperation of an armd arm (the same as the ``armd-teleop`` command).

    python clients/teleop.py [--arm desk6] [--connect tcp/HOST:7447]
    python clients/teleop.py leader --port /dev/ttyACM1 [--arm so101]

Press ``h`` in the program for the keys.
"""

from armd.teleop import main

if __name__ == "__main__":
    raise SystemExit(main())
