"""Emulator options: the ``emulator:`` section of a scenario YAML, overridden by command-line flags.

Validated with pydantic (unknown keys are errors); every error names the file and the key, e.g.::

    configs/x.yaml: emulator.loss: Input should be less than or equal to 1 (got 2)
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import flavours

Port = Annotated[int, Field(ge=1, le=65535)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class EmulatorConfigError(ValueError):
    """An emulator option that cannot be used; the message names the source and the key."""


class EmulatorConfig(BaseModel):
    """All emulator options with their defaults (see docs/emulator.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    flavor: Literal[flavours.names()] = flavours.names()[0]  # type: ignore[valid-type]  # the registered flavours
    base_port: Port = 14550  # vehicle S sends to 127.0.0.1:(base_port + S); GCS at base_port
    gcs_port: Port | None = None  # default: base_port
    vehicle_port_base: Annotated[int, Field(ge=0, le=65535)] | None = None  # local port base+S; 0: ephemeral
    speedup: Pos = 1.0
    physics_rate_hz: Annotated[float, Field(ge=200, le=5000)] = 200.0
    # airframe: accelerations followed through the flavour's jerk/lean limits and lag (sim_autopilot/airframe.py),
    # no speed cap but the airframe's; exact: the ideal double integrator, speed capped at v_max
    response: Literal["airframe", "exact"] = "airframe"
    # firmware: each link starts with the firmware's stock stream rates (ArduCopter: nothing but HEARTBEAT
    # until a SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM asks; PX4: its onboard/normal mode rates below);
    # all: every link streams at the rates below unasked (the emulator before it modelled ArduPilot's defaults)
    streams: Literal["firmware", "all"] = "firmware"
    origins: Literal["shared", "per-vehicle"] = "shared"
    lpn_rate_hz: NonNeg = 50.0
    gpi_rate_hz: NonNeg = 10.0
    attitude_rate_hz: NonNeg = 10.0
    gcs_lpn_rate_hz: NonNeg = 1.0  # the GCS link's defaults: PX4's normal-mode stream rates
    gcs_gpi_rate_hz: NonNeg = 5.0
    gcs_attitude_rate_hz: NonNeg = 15.0
    relay_rate_hz: NonNeg = 10.0  # neighbours' GLOBAL_POSITION_INT on each guidance link
    relay_range_m: Pos | None = None  # radio range; None: unlimited
    relay_batch: bool = True  # pack a tick's relayed messages into one datagram per link
    # the guidance links that hear the relay (sysids); None: every vehicle's. One process flying many nodes
    # shares one swarm picture fed by two links (apf_guidance/node/world.py swarm_roles), so spawn_cluster
    # --single-process relays to those two only instead of sending the same traffic 100 times over
    relay_listeners: tuple[int, ...] | None = None
    threat_rate_hz: NonNeg = 5.0  # ADSB_VEHICLE per threat on every link
    a_max_mps2: Pos | None = None  # vehicle limits; default: the scenario's params
    v_max_mps: Pos | None = None
    noise_sigma_m: NonNeg = 0.0  # positioning noise on reported positions
    wind_accel_ned_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # steady disturbance
    gust_sigma_mps2: NonNeg = 0.0  # white acceleration noise on top
    latency_ms: NonNeg = 0.0
    jitter_ms: NonNeg = 0.0
    loss: Annotated[float, Field(ge=0, le=1)] = 0.0
    failsafe_action: Literal["hold", "land"] = "hold"
    accept_any_source: bool = False
    signing_key_file: str | None = None
    log_path: str | None = None
    truth_rate_hz: Pos = 20.0
    stats_interval_s: NonNeg = 10.0  # simulated seconds between stats lines on stderr; 0: off
    grid_spacing_m: Pos = 4.0  # with --n and no scenario
    seed: int = 0

    @property
    def gcs(self) -> int:
        return self.gcs_port if self.gcs_port is not None else self.base_port

    def vehicle_port(self, sysid: int) -> int:
        """Local UDP port vehicle ``sysid`` binds (0: let the OS pick)."""
        if self.vehicle_port_base == 0:
            return 0
        base = self.vehicle_port_base if self.vehicle_port_base is not None else self.base_port + 1000
        return base + sysid


def build_config(section: dict[str, Any] | None, overrides: dict[str, Any], source: str = "<command line>") -> EmulatorConfig:
    """Merge the scenario's ``emulator`` section with command-line overrides (None values are skipped)."""
    data = dict(section or {})
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return EmulatorConfig.model_validate(data)
    except ValidationError as err:
        from apf_guidance.config_errors import format_errors  # the formatter every config section shares

        raise EmulatorConfigError(format_errors(err, source, prefix="emulator.", model=EmulatorConfig)) from None
