"""The world of robot processes: simulated vehicles, their autopilots and the air.

* :mod:`swarmlink.fleet.vehicle`: N multicopters as array state, a pure ``step`` with the
  simulator's kinematic rule, take-off, landing, command timeout and failsafe;
* :mod:`swarmlink.fleet.flight_controller`: their MAVLink side (pure ``handle`` and
  ``telemetry``);
* :mod:`swarmlink.fleet.medium`: the air — the simulator's channel and latency models on
  the true positions (pure ``transmit``);
* :mod:`swarmlink.fleet.world`: the UDP sockets and the fixed-rate scheduler around them;
* :mod:`swarmlink.fleet.timing`: how well a fleet's loops kept time, and whether the
  host's cores let them.
"""
