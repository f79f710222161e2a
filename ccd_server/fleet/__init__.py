"""Fleet coordination (pure): every robot's own path, timed so that no two robots meet.

Theory of operation. Each robot is planned alone on the map (D* Lite, ``ccd_server.planning``);
this package decides *when* each may drive its path. Once per navigation tick
:meth:`FleetCoordinator.coordinate` takes one :class:`FleetMember` per robot (position, radius,
speed, its path or None when parked, a priority key) and gives back one :class:`Clearance`:
GO (the whole path, or up to a hold point), WAIT, YIELD (to a retreat point) or PARKED, with the
robot's reserved schedule over the horizon.

- :mod:`~ccd_server.fleet.schedule`: velocity tuning of one robot along its polyline against
  space-time reservations (path-velocity decomposition, Kant & Zucker 1986).
- :mod:`~ccd_server.fleet.retreat`: where a robot yields to (BFS on its free raster).
- :mod:`~ccd_server.fleet.separation`: the hard separation guard on a plan sent
  (:func:`guard_path`) and the separation of schedules (:func:`min_separation`).
- :mod:`~ccd_server.fleet.coordinator`: prioritised planning with reservations (Silver 2005,
  cooperative/windowed A*; Open-RMF's traffic schedule), yielding, re-prioritisation and
  deadlock resolution; its theory of operation is there.
"""

from __future__ import annotations

from ccd_server.fleet.coordinator import FleetCoordinator
from ccd_server.fleet.members import Clearance, FleetMember, FleetStats, Instruction
from ccd_server.fleet.separation import guard_path, min_separation

__all__ = ["Clearance", "FleetCoordinator", "FleetMember", "FleetStats", "Instruction", "guard_path",
           "min_separation"]
