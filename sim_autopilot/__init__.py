"""sim_autopilot: a MAVLink double-integrator autopilot emulator (PX4 or ArduPilot flavour) for clusters.

See docs/emulator.md for the command line and the endpoint contract.
"""
