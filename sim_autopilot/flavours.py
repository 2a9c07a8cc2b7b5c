"""The autopilot flavours the emulator can be, registered by MAV_AUTOPILOT (as skybrush-server's ``autopilots/``).

A flavour is an :class:`~sim_autopilot.autopilot.Autopilot` subclass decorated with ``@register``: its state
machine (modes, arming, setpoints, failsafe) and its protocol hooks (SET_MODE's ACK id, broadcast rules,
AUTOPILOT_VERSION, stock parameters and stream rates). Adding a third flavour is one module imported here.
"""

from __future__ import annotations

from . import ardupilot, px4  # noqa: F401 - importing registers them
from .autopilot import REGISTRY, Autopilot


def names() -> tuple[str, ...]:
    """The flavour names, default first (the CLI's --flavor choices, the config's ``flavor`` values)."""
    return tuple(cls.flavor for cls in sorted(REGISTRY.values(), key=lambda c: not c.default))


def by_name(name: str) -> type[Autopilot]:
    for cls in REGISTRY.values():
        if cls.flavor == name:
            return cls
    raise KeyError(f"unknown flavour {name!r}; known are {list(names())}")


def by_mav_autopilot(mav_autopilot: int) -> type[Autopilot]:
    """The flavour whose HEARTBEAT carries ``mav_autopilot`` (MAV_AUTOPILOT_PX4 = 12, ARDUPILOTMEGA = 3)."""
    return REGISTRY[mav_autopilot]
