"""Fakes for the node's unit tests: a link that records what the node sends, and a tiny autopilot.

The fake autopilot is a point mass that obeys acceleration setpoints only while armed in OFFBOARD
(PX4) or GUIDED (ArduPilot), answers commands with COMMAND_ACK, and streams LOCAL_POSITION_NED,
HEARTBEAT and GPS_GLOBAL_ORIGIN. It is a test double, not an emulator.
"""

from __future__ import annotations

import asyncio
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from apf_guidance.node.config import GuidanceSection, NodeSettings  # noqa: E402
from apf_guidance.node.link import Link, make_mav  # noqa: E402
from apf_guidance.node.node import GuidanceNode  # noqa: E402
from apf_guidance.scenario import parse_scenario  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)


def one_vehicle_scenario(**extra):
    data = {
        "name": "unit", "vehicles": [{"sysid": 3, "start_ned_m": [0, 0, -5]}],
        "formations": {"a": {"shape": "explicit", "slots_ned_m": [[6, 0, -5]]},
                       "b": {"shape": "explicit", "slots_ned_m": [[6, 4, -5]]}},
        "schedule": [{"formation": "a"}],
        "geofence": {"min_ned_m": [-10, -10, -20], "max_ned_m": [20, 20, 0]},
        "guidance": {"start_timeout_s": 0.0},
    }
    data.update(extra)
    return parse_scenario(data)


class FakeLink(Link):
    def __init__(self, sysid: int = 3, compid: int = 191) -> None:
        super().__init__(sysid, compid)
        self.sent: list = []
        self.on_message = None
        self._decoder = make_mav(255, 0)

    async def start(self, on_message) -> None:
        self.on_message = on_message

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.stats.tx_messages += 1
        self.sent.extend(self._decoder.parse_buffer(buf) or [])

    def sent_of(self, name: str) -> list:
        return [m for m in self.sent if m.get_type() == name]


class FakeAutopilot:
    def __init__(self, link: FakeLink, flavor: str = "px4", sysid: int = 3, speedup: float = 10.0) -> None:
        self.link, self.flavor, self.sysid, self.speedup = link, flavor, sysid, speedup
        self.mav = make_mav(sysid, 1)
        self.parser = make_mav(255, 0)
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.t = 1.0
        self.armed = False
        self.mode = 0 if flavor == "ardupilot" else 3 << 16   # STABILIZE / POSCTL
        self.commands: list = []
        self.setpoint_times: list[float] = []
        self.telemetry = True
        self.deny: dict[int, int] = {}
        self.ack = True
        self.ack_target = (sysid, 191)   # whom the COMMAND_ACK is addressed to
        self._seen = 0
        self.takeoff_target: float | None = None
        self.vel_target: np.ndarray | None = None   # a velocity setpoint: followed by a P loop (5 /s)
        self.setpoints: list = []
        from apf_guidance.node.flavours import BY_NAME
        self.params = dict(BY_NAME[flavor].limit_params)
        self.answer_params = True
        self.intervals: dict[int, float] = {}      # SET_MESSAGE_INTERVAL asked: msgid -> us
        self.stream_unasked = True                 # False: as ArduCopter, no LOCAL_POSITION_NED until asked

    @property
    def guided(self) -> bool:
        return self.mode == 4 if self.flavor == "ardupilot" else (self.mode >> 16) & 0xFF == 6

    @property
    def wall_s(self) -> float:
        """The simulated wall clock: autopilot time / speed-up, so that the node's clock estimate sees a
        steady autopilot whatever the event loop's jitter (the node gets it as its ``wall``)."""
        return self.t / self.speedup

    def deliver(self, msg) -> None:
        buf = msg.pack(self.mav)
        for m in self.parser.parse_buffer(buf) or []:
            self.link.on_message(m, self.wall_s, ("127.0.0.1", 1))

    def _handle_sent(self) -> None:
        new = self.link.sent[self._seen:]
        self._seen = len(self.link.sent)
        for m in new:
            kind = m.get_type()
            if kind == "COMMAND_LONG":
                self.commands.append(m)
                res = self.deny.get(m.command, 0)
                if res == 0:
                    if m.command == 400:
                        self.armed = m.param1 == 1
                    elif m.command == 176:
                        self.mode = int(m.param2) if self.flavor == "ardupilot" else int(m.param2) << 16
                    elif m.command == 22:
                        self.takeoff_target = m.param7
                    elif m.command == 511:
                        self.intervals[int(m.param1)] = m.param2
                if self.ack:
                    self.deliver(self.mav.command_ack_encode(m.command, res, 0, 0, *self.ack_target))
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoint_times.append(self.t)
                self.setpoints.append(m)
                if self.armed and self.guided and self.takeoff_target is None:
                    use_vel, use_acc = not m.type_mask & 0x38, not m.type_mask & 0x1C0
                    self.vel_target = np.array([m.vx, m.vy, m.vz]) if use_vel else None
                    self.acc = np.array([m.afx, m.afy, m.afz]) if use_acc else np.zeros(3)
            elif kind == "PARAM_REQUEST_READ":
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                value = self.params.get(name.rstrip("\x00"))
                if value is not None and self.answer_params:
                    self.deliver(self.mav.param_value_encode(name.encode(), value, 9, len(self.params), 0))

    def step(self, dt: float = 0.02) -> None:
        self._handle_sent()
        self.t += dt
        if self.takeoff_target is not None:
            self.vel = np.array([0, 0, -1.0])
            if -self.pos[2] >= self.takeoff_target:
                self.takeoff_target, self.vel = None, np.zeros(3)
        else:
            if not (self.armed and self.guided):
                self.acc = np.zeros(3)
                self.vel = np.zeros(3)
            a = self.acc
            if self.vel_target is not None and self.armed and self.guided:
                a = a + 5.0 * (self.vel_target - self.vel)
            self.vel = self.vel + a * dt
        self.pos = self.pos + self.vel * dt
        if self.pos[2] > 0:
            self.pos[2], self.vel[2] = 0.0, min(0.0, self.vel[2])
        if not self.telemetry:
            return
        ms = int(self.t * 1000)
        if self.stream_unasked or self.intervals.get(32, 0) > 0:
            self.deliver(self.mav.local_position_ned_encode(ms, *self.pos, *self.vel))
        if ms % 500 < int(dt * 1000):
            ap = 12 if self.flavor == "px4" else 3
            base = 1 | (128 if self.armed else 0)
            self.deliver(self.mav.heartbeat_encode(2, ap, base, self.mode, 4 if self.armed else 3))
            self.deliver(self.mav.gps_global_origin_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7),
                                                           int(HOME[2] * 1000), 0))

    async def run_for(self, sim_s: float, dt: float = 0.02) -> None:
        for _ in range(int(round(sim_s / dt))):
            self.step(dt)
            await asyncio.sleep(dt / self.speedup)


@pytest.fixture
def make_node():
    made = []

    def factory(flavor="px4", arm=True, scenario=None, cfg=None, speedup=10.0, **settings):
        scenario = scenario or one_vehicle_scenario()
        link = FakeLink()
        cfg = cfg or GuidanceSection.model_validate(scenario.guidance)
        ap = FakeAutopilot(link, flavor, speedup=speedup)
        node = GuidanceNode(NodeSettings(sysid=3, connect="fake", arm=arm, **settings), scenario, cfg, link,
                            wall=lambda: ap.wall_s)
        made.append(node)
        return node, ap, link

    yield factory
    for n in made:
        for t in n._tasks:
            t.cancel()


__all__ = ["FakeAutopilot", "FakeLink", "one_vehicle_scenario", "mavlink"]


@pytest.fixture
def scenario_factory():
    return one_vehicle_scenario
