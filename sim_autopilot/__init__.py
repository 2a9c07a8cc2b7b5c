"""sim_autopilot: a MAVLink double-integrator autopilot emulator (PX4 or ArduPilot flavour) for clusters.

See docs/emulator.md for the command line and the endpoint contract.
"""

import os

# The emulator speaks MAVLink 2 from the first packet. pymavlink's mavutil (whose PX4 and ArduCopter mode
# tables px4.py and ardupilot.py use) picks its default dialect once, at import, from MAVLINK20: set it
# before any module of this package imports mavutil, as testing.py and the guidance node do.
os.environ.setdefault("MAVLINK20", "1")
