"""The live 3-D view of a cluster: MAVLink in, Foxglove scene out over foxglove-sdk's WebSocket server.

One concept per module: :mod:`.picture` (what is known of the swarm, pure), :mod:`.messages` (the
MAVLink contract: what is read, what is asked for), :mod:`.scene` (a frame as Foxglove messages, pure),
:mod:`.link` (the ground-station connection), :mod:`.server` (the WebSocket server and its topics),
:mod:`.cli` (``python3 -m apf_guidance.live``). docs/live.md describes what appears and why.
"""
