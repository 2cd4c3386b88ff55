"""Serial servo buses: protocol codecs (pure), the bus client, calibration, the emulator."""

from armd.bus.calibration import Calibration, JointCalibration, TickMap
from armd.bus.client import BusClient
from armd.bus.feetech import PROTOCOLS, SCS, STS, Protocol, ServoError

__all__ = ["PROTOCOLS", "SCS", "STS", "BusClient", "Calibration", "JointCalibration", "Protocol",
           "ServoError", "TickMap"]
