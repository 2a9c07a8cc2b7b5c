"""The asyncio guidance node: link, world picture, controller tick, vehicle manager, CLI.

Functional core (``world``, ``controller``, ``mission``, ``vehicle`` decisions) and an I/O shell
(``link``, ``node``, ``cli``). Nothing here imports ``sim_autopilot``: the node learns everything
through MAVLink or its config. All vectors are local NED (z down) in metres, m/s, m/s^2.
"""
