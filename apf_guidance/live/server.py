"""The Foxglove WebSocket server of the live view (foxglove-sdk) and its topics; a thin shell.

Topics (all protobuf, Foxglove's well-known schemas; the ones the run logs also have keep their names,
so the same layout opens a log):

- ``/tf`` foxglove.FrameTransforms: ``ned`` under the ENU ``world`` frame;
- ``/scene/scenario`` SceneUpdate: obstacles and geofence (from the scenario YAML);
- ``/scene/formation``: the slots of the formation flown now; ``/scene/vehicles``: ``uav/<sysid>``;
  ``/scene/trails``; ``/scene/forces``: the nodes' field arrows; ``/scene/threats``;
- ``/log`` foxglove.Log: STATUSTEXT of vehicles and nodes.

Foxglove's WebSocket protocol keeps no message for a late subscriber, so ``/tf`` and
``/scene/scenario`` are sent again after every new subscription and every ``static_period_s``.
The server has its own :class:`foxglove.Context`, so nothing of it reaches an MCAP writer in the same
process (the run logs have theirs).
"""

from __future__ import annotations

import threading
from typing import Any

import foxglove
from foxglove.messages import FrameTransforms, Log, SceneUpdate

TOPICS = {"/tf": FrameTransforms, "/scene/scenario": SceneUpdate, "/scene/formation": SceneUpdate,
          "/scene/vehicles": SceneUpdate, "/scene/trails": SceneUpdate, "/scene/forces": SceneUpdate,
          "/scene/threats": SceneUpdate, "/log": Log}


class _Subscriptions:
    """foxglove-sdk server listener (called from its threads): notes that static topics are due."""

    def __init__(self) -> None:
        self.new = threading.Event()
        self.count = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.count += 1
        self.new.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass


class LiveServer:
    """The WebSocket server bound to ``host:port`` (0: the OS picks) and one channel per topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, name: str = "apf-guidance live") -> None:
        self.ctx = foxglove.Context()
        self.subs = _Subscriptions()
        self.channels: dict[str, Any] = {}
        for topic, cls in TOPICS.items():
            s = cls.get_schema()
            self.channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                message_encoding="protobuf", context=self.ctx, metadata={"frame": "ned under ENU world"})
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx,
                                            server_listener=self.subs)
        self.host = host
        self.bytes_sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        if data:
            self.channels[topic].log(data, log_time=t_ns)
            self.bytes_sent += len(data)

    def stop(self) -> None:
        self.server.stop()
