"""The node's settings: the scenario's ``guidance:`` section (pydantic, extra keys forbidden) and the CLI.

Every error names the file, the key and the fix, like the scenario loader (``config_errors``)::

    configs/x.yaml: guidance.telemetry_timeout_s: Input should be greater than 0 (got -1)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..config_errors import format_errors
from ..scenario import Scenario, ScenarioError

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class GuidanceSection(BaseModel):
    """The ``guidance:`` section of a scenario file. All times are autopilot seconds unless noted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    telemetry_timeout_s: Positive = 0.5       # own LOCAL_POSITION_NED older than this: stop commanding
    neighbour_timeout_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = 1.0
                                              # a neighbour (GLOBAL_POSITION_INT) is fresh this long after its
                                              # last report (10 periods at neighbour_rate_hz); then a formation
                                              # member is stale and a vehicle within its reach holds
                                              # (apf_guidance/neighbour_freshness.py), any other sysid is dropped
    threat_timeout_s: Positive = 3.0          # drop a threat (ADSB_VEHICLE) older than this
    heartbeat_period_s: Positive = 1.0        # companion HEARTBEAT period (wall-clock seconds)
    command_timeout_s: Positive = 1.0         # wait this long (wall) for a COMMAND_ACK before a retry
    command_retries: Annotated[int, Field(ge=0, le=20)] = 4   # retries after the first attempt
    offboard_warmup_s: Positive = 1.2         # PX4: stream setpoints this long before asking OFFBOARD
    start_tolerance_m: Positive = 0.5         # "at the take-off point" for the mission start gate
    start_timeout_s: NonNegative = 20.0       # start anyway this long after arriving at the take-off point
    takeoff_reached_fraction: Annotated[float, Field(gt=0, le=1)] = 0.9  # ArduPilot: climb done at 90 %
    geofence_margin_m: NonNegative = 0.5      # keep this far inside the geofence box
    threat_radius_m: Positive = 0.5           # radius of an ADSB threat whose callsign is not in the config
    extrapolate: bool = True                  # move neighbours/threats forward by velocity x age
    setpoint_interval_request: bool = True    # ask the autopilot for LOCAL_POSITION_NED every T
    neighbour_rate_hz: Positive = 10.0        # ask the own autopilot for GLOBAL_POSITION_INT at this rate: it is
                                              # what the router forwards to the other vehicles as their neighbour
    stream_retry_s: Positive = 2.0            # re-ask for a stream that has not arrived after this long (wall)
    # what the node streams: velocity (the APF's velocity field F/K_fri within v_max: a held target is a bounded
    # velocity), accel (acceleration only, the paper's input), velaccel (velocity + acceleration feed-forward)
    setpoint: Literal["velocity", "accel", "velaccel"] = "velocity"
    velocity_response_s: NonNegative = 0.5    # time the autopilot takes to follow a velocity target (geofence rule)
    velocity_barrier: bool = True             # velocity targets: stopping-distance barrier for neighbours and
                                              # obstacles, right-hand rule (apf_guidance/velocity_barrier.py)
                                              # (method: paper; method: safe runs the safety layer instead)
    tracking_margin_m: NonNegative = 0.5      # method: safe with velocity targets: added to the safety layer's
                                              # pair distance and margins, for the autopilot's lag behind the
                                              # reference velocity it tracks (apf_guidance/velocity_reference.py)
    reference_slack_mps: Positive = 0.5       # method: safe: the reference velocity stays this close to the
                                              # vehicle's measured velocity
    read_autopilot_limits: bool = True        # read the tilt/accel/speed/timeout parameters and fly inside them
    max_stop_distance_m: Positive = 10.0      # refuse to fly if the vehicle could travel further after the node dies
    log_every: Annotated[int, Field(ge=1)] = 5  # state log: every k-th tick (5: 10 Hz at T = 0.02 s)
    signing_key_file: str | None = None       # MAVLink 2 signing key file (relative to this file; --signing-key wins)


def load_guidance(scenario: Scenario) -> GuidanceSection:
    """Validate ``scenario.guidance``; ScenarioError naming file, key and fix on a problem."""
    try:
        return GuidanceSection.model_validate(scenario.guidance or {})
    except ValidationError as err:
        raise ScenarioError(format_errors(err, scenario.source, prefix="guidance.", model=GuidanceSection)) from None


@dataclass(frozen=True)
class NodeSettings:
    """Per-node settings from the command line (one per sysid)."""

    sysid: int
    connect: str                   # pymavlink connection string, or "udpin:HOST:PORT" (the default)
    baud: int = 57600
    compid: int = 191              # MAV_COMP_ID_ONBOARD_COMPUTER
    arm: bool = False              # may arm, change mode and take off
    takeoff_alt_m: float | None = None  # None: the scenario's start altitude
    flavor: str = "auto"           # auto: from the HEARTBEAT's autopilot field; else a name in flavours.py (CLI-checked)
    log_path: str | None = None
    statustext: bool = True        # report events to the GCS with STATUSTEXT
