"""The asyncio guidance node: one module per concept.

Functional core (pure, explicit times): ``protocol`` (MAVLink messages -> typed events, and the encoders),
``world`` (own state, the autopilot clock and its queueing-delay estimate, the shared swarm picture with
positions and velocities, who decodes the swarm traffic), ``mission`` (which goal), ``controller`` and
``tick`` (rows + swarm snapshot -> accelerations / velocity targets), ``flavours`` (PX4 / ArduPilot hooks,
registered by MAV_AUTOPILOT), ``vehicle`` (mode and arming decisions), ``autopilot_limits`` (what the
autopilot allows), ``stats``. I/O shells: ``link`` (UDP or any pymavlink connection; drains its socket),
``commands`` (COMMAND_LONG/ACK), ``autopilot_setup`` (streams, parameters), ``node_log``, ``node`` (wiring and
lifecycle), ``cli``. Nothing here imports ``sim_autopilot``: the node learns everything through MAVLink or
its config. All vectors are local NED (z down) in metres, m/s, m/s^2.
"""
