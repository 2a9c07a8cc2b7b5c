"""The live view: the picture (MAVLink numbers -> swarm frame), its Foxglove scene, and the process
itself seen through a real Foxglove WebSocket client (protocol foxglove.websocket.v1, which foxglove-sdk
serves under the name foxglove.sdk.v1: serverInfo,
advertise, subscribe, binary message data, protobuf decoded with the schema the server advertises)."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from apf_guidance.frames import ned_to_geodetic  # noqa: E402
from apf_guidance.live import scene  # noqa: E402
from apf_guidance.live.messages import Reader, Status  # noqa: E402
from apf_guidance.live.picture import LivePicture  # noqa: E402
from apf_guidance.scenario import load_scenario  # noqa: E402

pytest.importorskip("google.protobuf")
from foxglove.messages import SceneUpdate  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from google.protobuf.json_format import MessageToDict  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "configs" / "formation_change.yaml"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _message_class(schema_name: str, fds: bytes):
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(fds).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


_SCENE = _message_class("foxglove.SceneUpdate", SceneUpdate.get_schema().data)


def _decode_scene(data: bytes) -> dict:
    return MessageToDict(_SCENE.FromString(data), preserving_proto_field_name=True)


def _entities(d: dict) -> dict[str, dict]:
    return {e["id"]: e for e in d.get("entities", [])}


def _position(prim: dict) -> np.ndarray:
    p = prim["pose"]["position"]
    return np.array([p.get("x", 0.0), p.get("y", 0.0), p.get("z", 0.0)])


def _geo(picture: LivePicture, ned) -> tuple[int, int, int]:
    lat, lon, alt = ned_to_geodetic(np.asarray(ned, float), picture.home)
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(alt) * 1e3))


@pytest.fixture
def scenario():
    return load_scenario(SCENARIO)


# ------------------------------------------------------------------------------------------ the picture
def test_picture_places_vehicles_in_the_swarm_frame(scenario):
    pic = LivePicture(scenario)
    want = {3: [1.0, 2.0, -3.0], 7: [-4.5, 10.25, -12.0]}
    for s, ned in want.items():
        assert pic.update_vehicle(s, *_geo(pic, ned), 150, -20, 5, now_s=0.0)
    f = pic.frame(0.1)
    assert f.sysids == (3, 7)
    assert np.allclose(f.pos_ned_m, [want[3], want[7]], atol=0.02)   # degE7 / mm quantisation
    assert np.allclose(f.vel_ned_mps[0], [1.5, -0.2, 0.05])


def test_picture_drops_and_counts_bad_input(scenario):
    pic = LivePicture(scenario)
    assert not pic.update_vehicle(1, 0, 0, 0, 0, 0, 0, 0.0)                 # no fix
    assert not pic.update_vehicle(1, 950_000_000, 10, 0, 0, 0, 0, 0.0)      # latitude > 90 deg
    assert not pic.update_arrow(1, "APF_ATT", float("nan"), 0.0, 0.0, 0.0)
    assert not pic.update_arrow(1, "APF_XYZ", 1.0, 0.0, 0.0, 0.0)
    assert not pic.update_threat(5, "red", 473977420, 85455940, 498000, 0, 0.0)   # no VALID_COORDS
    assert not pic.update_node_step(1, len(scenario.schedule), 0.0)
    assert dict(pic.dropped) == {"vehicle_bad_position": 2, "arrow_not_finite": 1, "arrow_unknown_name": 1,
                                 "threat_bad_position": 1, "node_bad_step": 1}
    f = pic.frame(0.0)
    assert f.sysids == () and f.threat_names == () and f.arrows == {} and f.step is None


def test_threats_keep_distinct_names_and_the_scenario_radius():
    import dataclasses

    sc = load_scenario(REPO / "configs" / "moving_threats.yaml")
    sc = dataclasses.replace(sc, threats=(dataclasses.replace(sc.threats[0], radius_m=1.25), *sc.threats[1:]))
    pic = LivePicture(sc)
    pic.update_threat(0xAD0001, "red", *_geo(pic, [20, 15, -10]), 3, now_s=0.0)
    pic.update_threat(0xAD0002, "red", *_geo(pic, [20, -15, -10]), 3, now_s=0.0)
    pic.update_threat(0xAD0003, "", *_geo(pic, [0, 0, -30]), 3, now_s=0.0)
    f = pic.frame(0.0)
    assert f.threat_names == ("AD0003", "red-AD0001", "red-AD0002")      # unique entity ids
    assert np.allclose(f.threat_pos_ned_m[1], [20, 15, -10], atol=0.02)
    assert list(f.threat_radii_m) == [0.5, 1.25, 1.25]   # the scenario's radius by callsign, else 0.5 m


def test_picture_forgets_the_stale_and_reports_them_gone(scenario):
    pic = LivePicture(scenario, stale_s=2.0)
    pic.update_vehicle(1, *_geo(pic, [0, 0, -10]), 0, 0, 0, now_s=0.0)
    pic.update_vehicle(2, *_geo(pic, [0, 4, -10]), 0, 0, 0, now_s=0.0)
    pic.update_threat(0xAD0000, "red", *_geo(pic, [20, 15, -10]), 3, now_s=0.0)
    assert pic.frame(1.0).sysids == (1, 2)
    pic.update_vehicle(2, *_geo(pic, [0, 4.5, -10]), 0, 0, 0, now_s=2.5)
    f = pic.frame(3.0)
    assert f.sysids == (2,) and f.gone_vehicles == (1,) and f.gone_threats == ("red",)
    assert pic.frame(3.5).gone_vehicles == ()


def test_picture_trails_follow_the_vehicle(scenario):
    pic = LivePicture(scenario, trail_s=2.0, trail_period_s=0.5)
    for k in range(10):
        pic.update_vehicle(1, *_geo(pic, [k, 0, -10]), 0, 0, 0, now_s=0.5 * k)
        f = pic.frame(0.5 * k)
    trail = f.trails[0]
    assert np.allclose(trail[:, 0], [5, 6, 7, 8, 9], atol=0.02)   # the last 2 s, one point per 0.5 s
    assert np.allclose(trail[-1], f.pos_ned_m[0])
    pic.update_vehicle(1, *_geo(pic, [9.5, 0, -10]), 0, 0, 0, now_s=4.7)
    trail = pic.frame(4.7).trails[0]                  # between points: ends at the current position
    assert np.allclose(trail[:, 0], [5, 6, 7, 8, 9, 9.5], atol=0.02)


def test_formation_is_the_largest_step_the_fresh_nodes_report(scenario):
    pic = LivePicture(scenario, stale_s=3.0)
    assert pic.frame(0.0).formation == scenario.schedule[0].formation
    pic.update_node_step(1, 0, 0.0)
    pic.update_node_step(2, 1, 0.0)
    f = pic.frame(1.0)
    assert f.step == 1 and f.formation == scenario.schedule[1].formation
    assert np.array_equal(f.slots_ned_m, scenario.formations[f.formation])
    pic.update_node_step(1, 0, 3.5)                   # node 2 fell silent
    assert pic.frame(4.0).step == 0


def test_reader_asks_a_silent_vehicle_for_positions_once_a_second(scenario):
    pic = LivePicture(scenario)
    rd = Reader(pic)
    mav = mavlink.MAVLink(None, 4, 1)
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3)
    hb.pack(mav)
    assert rd.apply(hb, 10.0) is None                 # first heard: it may stream unasked
    assert rd.apply(hb, 11.0) is None
    assert rd.apply(hb, 11.6) == 4                    # 1.5 s without a position: ask sysid 4
    assert rd.apply(hb, 12.1) is None                 # not again within a second
    assert rd.apply(hb, 12.6) == 4
    gpi = mavlink.MAVLink_global_position_int_message(0, *_geo(pic, [1, 2, -3]), 3000, 0, 0, 0, 0)
    gpi.pack(mav)
    rd.apply(gpi, 12.7)
    assert rd.apply(hb, 13.9) is None                 # it streams now
    node = mavlink.MAVLink(None, 4, 191)
    nhb = mavlink.MAVLink_heartbeat_message(18, 8, 0, 1, 4, 3)
    nhb.pack(node)
    assert rd.apply(nhb, 14.0) is None and pic.step(14.0) == 1
    st = mavlink.MAVLink_statustext_message(4, b"takeover")
    st.pack(node)
    assert rd.apply(st, 14.1) == Status(4, 191, 4, "takeover")


# ------------------------------------------------------------------------------------------ the scene
def test_scene_decodes_to_the_picture(scenario):
    pic = LivePicture(scenario)
    pic.update_vehicle(3, *_geo(pic, [1, 2, -3]), 0, 0, 0, now_s=0.0)
    pic.update_arrow(3, "APF_ATT", 0.0, 2.0, 0.0, 0.0)      # east
    pic.update_arrow(3, "APF_REP", 0.0, 0.0, 0.0, 0.0)      # zero: no arrow
    pic.update_threat(0xAD0001, "red", *_geo(pic, [20, 15, -10]), 3, now_s=0.0)
    f = pic.frame(0.0)
    veh = _entities(_decode_scene(scene.vehicles_scene(f, 123, 0.5)))
    assert np.allclose(_position(veh["uav/3"]["spheres"][0]), [1, 2, -3], atol=0.02)
    assert veh["uav/3"]["texts"][0]["text"] == "3" and veh["uav/3"]["frame_id"] == "ned"
    forces = _entities(_decode_scene(scene.arrows_scene(f, 123, 0.5)))
    (arrow,) = forces["forces/3"]["arrows"]
    q = arrow["pose"]["orientation"]
    # +x turned by q: the arrow points east (y) in the ned frame
    x = np.array([1 - 2 * (q.get("y", 0) ** 2 + q.get("z", 0) ** 2), 2 * (q.get("x", 0) * q.get("y", 0) + q.get("w", 0) * q.get("z", 0)),
                  2 * (q.get("x", 0) * q.get("z", 0) - q.get("w", 0) * q.get("y", 0))])
    assert np.allclose(x, [0, 1, 0], atol=1e-9)
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(1.0)   # 0.5 m per m/s^2 x 2
    thr = _entities(_decode_scene(scene.threats_scene(f, 123)))
    assert np.allclose(_position(thr["threat/red"]["spheres"][0]), [20, 15, -10], atol=0.02)
    form = _entities(_decode_scene(scene.formation_scene(f, 123)))["formation"]
    got = np.array([_position(c) for c in form["cubes"]])
    assert np.allclose(got, scenario.formations["rectangle"])
    assert "rectangle" in form["texts"][0]["text"]
    static = _entities(_decode_scene(scene.static_scene(scenario, 123)))
    assert set(static) == {"obstacles", "geofence"}                     # no formation: drawn live
    gone = _decode_scene(scene.vehicles_scene(pic.frame(10.0), 124, 0.5))
    assert [d["id"] for d in gone["deletions"]] == ["uav/3"]


# ------------------------------------------------------------------------------------------ the process
class FoxgloveClient:
    """A minimal Foxglove WebSocket protocol client: subscribes to every advertised channel and keeps
    the latest decoded message per topic."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, dict] = {}
        self.latest: dict[str, dict] = {}
        self.counts: dict[str, int] = {}
        self._classes: dict[str, type] = {}

    async def pump(self, until, timeout_s: float) -> None:
        """Handle frames until ``until(self)`` holds."""
        async def loop():
            while not until(self):
                await self._handle(await self.ws.recv())
        try:
            await asyncio.wait_for(loop(), timeout_s)
        except TimeoutError:
            raise AssertionError(f"not seen within {timeout_s} s; latest: {json.dumps(self.latest)[:3000]}") from None

    async def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                new = []
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                    sid = len(self.subs) + 1
                    self.subs[sid] = ch
                    new.append({"id": sid, "channelId": ch["id"]})
                await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            return
        assert frame[0] == 0x01, "binary opcode: message data"
        sid, _ts = struct.unpack_from("<IQ", frame, 1)
        ch = self.subs[sid]
        assert ch["encoding"] == "protobuf"
        cls = self._classes.get(ch["schemaName"])
        if cls is None:
            cls = self._classes[ch["schemaName"]] = _message_class(ch["schemaName"], base64.b64decode(ch["schema"]))
        self.latest[ch["topic"]] = MessageToDict(cls.FromString(frame[13:]), preserving_proto_field_name=True)
        self.counts[ch["topic"]] = self.counts.get(ch["topic"], 0) + 1


def _start_live(tmp_path: Path, *extra: str, scenario_file: Path = SCENARIO) -> tuple[subprocess.Popen, int, int]:
    """The live view on OS-chosen ports; ready when it has printed both addresses."""
    out = open(tmp_path / "live.log", "w+b")  # noqa: SIM115
    p = subprocess.Popen([sys.executable, "-u", "-m", "apf_guidance.live", "--scenario", str(scenario_file),
                          "--connect", "udpin:127.0.0.1:0", "--port", "0", *extra],
                         stdout=subprocess.PIPE, stderr=out, cwd=REPO, start_new_session=True)
    udp = ws = None
    deadline = time.monotonic() + 30
    while (udp is None or ws is None) and time.monotonic() < deadline:
        line = p.stdout.readline().decode()
        if not line:
            break
        if line.startswith("live: MAVLink from udp "):
            udp = int(line.rsplit(":", 1)[1])
        elif line.startswith("live: Foxglove WebSocket at ws://"):
            ws = int(line.split("ws://", 1)[1].split()[0].rsplit(":", 1)[1])
    if udp is None or ws is None:
        p.kill()
        out.seek(0)
        raise AssertionError(f"live view did not start: {out.read().decode(errors='replace')}")
    return p, udp, ws


def _stop(p: subprocess.Popen) -> str:
    p.terminate()
    try:
        rest, _ = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        rest, _ = p.communicate()
    return rest.decode(errors="replace")


async def _client(ws_port: int, refused_for_s: float = 30.0):
    """A connected client. A refused connection is tried again for ``refused_for_s``: a caller that only
    knows the view was started (spawn_cluster prints the address when it starts the process) cannot see
    when the server listens, and on a loaded machine the view's imports take seconds."""
    from websockets.asyncio.client import connect

    deadline = time.monotonic() + refused_for_s
    while True:
        try:
            # foxglove-sdk's server accepts only the subprotocol's new name "foxglove.sdk.v1" (the same
            # protocol as foxglove.websocket.v1, renamed); a client offers both, as the Foxglove app does
            ws = await connect(f"ws://127.0.0.1:{ws_port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    assert ws.subprotocol == "foxglove.sdk.v1"
    return ws


def _vehicles(c: FoxgloveClient) -> dict[int, np.ndarray]:
    d = c.latest.get("/scene/vehicles", {})
    return {int(i.split("/")[1]): _position(e["spheres"][0]) for i, e in _entities(d).items()}


async def test_live_process_publishes_what_a_vehicle_sends(tmp_path, scenario):
    pytest.importorskip("websockets")
    live, udp_port, ws_port = _start_live(tmp_path)
    try:
        pic = LivePicture(scenario)   # only for the geodetic conversion about the scenario's home
        veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        veh.bind(("127.0.0.1", 0))
        veh.setblocking(False)
        dest = ("127.0.0.1", udp_port)
        mavs = {s: mavlink.MAVLink(None, s, 1) for s in (1, 2, 3)}
        node = mavlink.MAVLink(None, 2, 191)
        adsb = mavlink.MAVLink(None, 1, 1)
        sent = {1: [0.0, 0.0, -10.0], 2: [3.0, -4.0, -10.5], 3: [12.25, 7.5, -9.0]}
        # the vehicle says only HEARTBEAT until asked, as ArduCopter does
        asked: set[int] = set()
        gcs_beats = 0
        t_end = time.monotonic() + 15
        while (len(asked) < 3 or not gcs_beats) and time.monotonic() < t_end:
            for m in mavs.values():
                veh.sendto(m.heartbeat_encode(2, 3, 81, 4, 3, 3).pack(m), dest)
            await asyncio.sleep(0.1)
            while True:
                try:
                    data = veh.recv(65536)
                except BlockingIOError:
                    break
                for msg in mavlink.MAVLink(None, 1, 1).parse_buffer(data) or []:
                    if msg.get_type() == "COMMAND_LONG" and msg.command == 511 and msg.param1 == 33:
                        asked.add(msg.target_system)
                    elif (msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS
                          and (msg.get_srcSystem(), msg.get_srcComponent()) == (255, 190)):
                        gcs_beats += 1     # a ground station's HEARTBEAT: the autopilots' route to the view
        assert asked == {1, 2, 3}
        assert gcs_beats >= 1

        def feed() -> None:
            for s, m in mavs.items():
                veh.sendto(m.global_position_int_encode(0, *_geo(pic, sent[s]), 10000, 0, 0, 0, 0).pack(m), dest)
            veh.sendto(node.heartbeat_encode(18, 8, 0, 1, 4, 3).pack(node), dest)          # schedule step 1
            veh.sendto(node.debug_vect_encode(b"APF_REP", 0, -1.0, 0.0, 0.0).pack(node), dest)
            lat, lon, alt = _geo(pic, [20, 15, -10])
            veh.sendto(adsb.adsb_vehicle_encode(0xAD0000, lat, lon, 1, alt, 0, 150, 0, b"red", 14, 0, 0x5F, 0)
                       .pack(adsb), dest)
            veh.sendto(b"\xfd\x09garbage that is not MAVLink", dest)                          # counted, ignored

        ws = await _client(ws_port)
        c = FoxgloveClient(ws)

        async def feeding():
            while True:
                feed()
                await asyncio.sleep(0.1)

        task = asyncio.create_task(feeding())
        try:
            def ready(cl: FoxgloveClient) -> bool:
                v = _vehicles(cl)
                return (len(v) == 3 and "/scene/scenario" in cl.latest and "/tf" in cl.latest
                        and "formation" in _entities(cl.latest.get("/scene/formation", {}))
                        and "cross" in _entities(cl.latest["/scene/formation"])["formation"]["texts"][0]["text"]
                        and _entities(cl.latest.get("/scene/forces", {})).get("forces/2", {}).get("arrows")
                        and "threat/red" in _entities(cl.latest.get("/scene/threats", {}))
                        and len(_entities(cl.latest.get("/scene/trails", {}))) == 3)
            await c.pump(ready, 20)
            st = mavs[3]
            veh.sendto(st.statustext_encode(4, b"hello from the test").pack(st), dest)
            await c.pump(lambda cl: "/log" in cl.latest, 10)
        finally:
            task.cancel()
            await ws.close()
        assert c.server_info["name"] == "apf-guidance live"
        assert {ch["topic"] for ch in c.channels.values()} >= {"/tf", "/scene/scenario", "/scene/vehicles",
                                                               "/scene/trails", "/scene/formation", "/scene/forces",
                                                               "/scene/threats", "/log"}
        v = _vehicles(c)
        for s, ned in sent.items():
            assert np.allclose(v[s], ned, atol=0.02), (s, v[s], ned)
        form = _entities(c.latest["/scene/formation"])["formation"]
        assert np.allclose(np.array([_position(k) for k in form["cubes"]]), scenario.formations["cross"])
        (arrow,) = _entities(c.latest["/scene/forces"])["forces/2"]["arrows"]
        assert np.allclose(_position(arrow), sent[2], atol=0.02)
        thr = _entities(c.latest["/scene/threats"])["threat/red"]
        assert np.allclose(_position(thr["spheres"][0]), [20, 15, -10], atol=0.02)
        tf = c.latest["/tf"]["transforms"][0]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "ned")
        log = c.latest["/log"]
        assert log["message"] == "hello from the test" and log["name"] == "3/1" and log["level"] == "WARNING"
    finally:
        summary = _stop(live)
    assert "bad" in summary and " 0 bad" not in summary, summary      # the garbage was counted


@pytest.mark.slow
async def test_live_view_of_the_emulator(tmp_path, scenario):
    """A short emulator run (ArduPilot flavour: nothing but HEARTBEAT until asked) sending its ground-station
    traffic to the live view: all nine vehicles appear where the emulator put them, and its threats."""
    pytest.importorskip("websockets")
    from sim_autopilot.testing import free_base_port

    live, udp_port, ws_port = _start_live(tmp_path)
    base = free_base_port(12)
    emu_log = open(tmp_path / "emu.log", "wb")  # noqa: SIM115
    emu = subprocess.Popen([sys.executable, "-m", "sim_autopilot", "--scenario", str(SCENARIO), "--flavor", "ardupilot",
                            "--base-port", str(base), "--gcs-port", str(udp_port), "--vehicle-port-base", "0"],
                           stdout=emu_log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        ws = await _client(ws_port)
        c = FoxgloveClient(ws)
        try:
            names = {f"threat/{th.name[:8]}" for th in scenario.threats}
            await c.pump(lambda cl: len(_vehicles(cl)) == scenario.n
                         and set(_entities(cl.latest.get("/scene/threats", {}))) == names, 40)
        finally:
            await ws.close()
        v = _vehicles(c)
        starts = np.asarray(scenario.starts_ned_m, float)
        got = np.array([v[s] for s in scenario.sysids])
        assert np.allclose(got[:, :2], starts[:, :2], atol=0.05)     # on the ground at their start points
        assert np.all(np.abs(got[:, 2]) < 0.5)
    finally:
        emu.terminate()
        try:
            emu.wait(10)
        except subprocess.TimeoutExpired:
            emu.kill()
        emu_log.close()
        summary = _stop(live)
    assert "position requests" in summary


@pytest.mark.slow
async def test_live_view_shows_each_nodes_arrows_through_the_emulator(tmp_path):
    """Three guidance nodes fly the emulator (PX4 flavour); the emulator's ground-station traffic goes to the
    live view, which says its HEARTBEAT as a ground station does: the nodes' DEBUG_VECT and HEARTBEAT reach it
    through the emulator's forwarding (as PX4 routes a companion's messages), so every vehicle gets its arrows
    (attraction green at least; a zero part draws no arrow) and the formation label is the nodes' step."""
    pytest.importorskip("websockets")
    from apf_guidance.live.scene import ARROW_COLOURS as SCENE_COLOURS
    from sim_autopilot.testing import free_base_port

    three = REPO / "tests" / "e2e" / "configs" / "three_short.yaml"
    live, udp_port, ws_port = _start_live(tmp_path, scenario_file=three)
    base = free_base_port(8)
    logs = {k: open(tmp_path / f"{k}.log", "wb") for k in ("emu", "nodes")}  # noqa: SIM115
    emu = subprocess.Popen([sys.executable, "-m", "sim_autopilot", "--scenario", str(three), "--flavor", "px4",
                            "--base-port", str(base), "--gcs-port", str(udp_port), "--vehicle-port-base", "0",
                            "--speedup", "2"], stdout=logs["emu"], stderr=subprocess.STDOUT, cwd=REPO,
                           start_new_session=True)
    nodes = subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1-3", "--base-port",
                              str(base), "--config", str(three), "--arm"], stdout=logs["nodes"],
                             stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    green = SCENE_COLOURS["attraction"]

    def arrows(cl: FoxgloveClient) -> dict[int, list]:
        ents = _entities(cl.latest.get("/scene/forces", {}))
        return {s: ents.get(f"forces/{s}", {}).get("arrows", []) for s in (1, 2, 3)}

    def has_green(arr: list) -> bool:
        return any(abs(a["color"].get("g", 0.0) - green[1]) < 1e-3 and abs(a["color"].get("r", 0.0) - green[0]) < 1e-3
                   for a in arr)

    try:
        ws = await _client(ws_port)
        c = FoxgloveClient(ws)
        try:
            await c.pump(lambda cl: all(has_green(a) for a in arrows(cl).values())
                         and "no node heard" not in _entities(cl.latest.get("/scene/formation", {}))
                         .get("formation", {}).get("texts", [{"text": "no node heard"}])[0]["text"], 90)
        finally:
            await ws.close()
        v = _vehicles(c)
        for s, arr in arrows(c).items():
            assert 1 <= len(arr) <= 3
            for a in arr:     # drawn from the vehicle (the two topics' latest frames may be 0.1 s apart)
                assert np.linalg.norm(_position(a) - v[s]) < 1.0, (s, _position(a), v[s])
    finally:
        for p in (nodes, emu):
            p.terminate()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
        _stop(live)


def test_layout_shows_every_scene_topic_and_the_log():
    from apf_guidance.live.server import TOPICS

    layout = json.loads((REPO / "configs" / "foxglove" / "cluster_layout.json").read_text())
    panels = layout["configById"]
    three_d = panels[layout["layout"]["first"]]
    assert three_d["followTf"] == "world"                    # the ENU frame /tf defines
    assert {t for t, s in three_d["topics"].items() if s["visible"]} == {t for t in TOPICS if t.startswith("/scene/")}
    assert panels[layout["layout"]["second"]]["topicToRender"] == "/log"


def test_bad_addresses_give_one_line_and_status_2():
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)     # a WebSocket port already taken
    held.bind(("127.0.0.1", 0))
    held.listen()
    taken = held.getsockname()[1]
    try:
        cases = {("--connect", "udpin:127.0.0.1:99999", "--port", "0"): "port 0-65535",
                 ("--connect", "bogus://x", "--port", "0"): "cannot open MAVLink connection bogus://x",
                 ("--connect", "udpin:127.0.0.1:0", "--port", str(taken)): f"cannot serve WebSocket on 127.0.0.1:{taken}"}
        for args, want in cases.items():
            p = subprocess.run([sys.executable, "-m", "apf_guidance.live", "--scenario", str(SCENARIO), *args,
                                "--duration", "1"], cwd=REPO, capture_output=True, text=True, timeout=60)
            assert p.returncode == 2, (args, p.stdout, p.stderr)
            assert want in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    finally:
        held.close()
