"""``swarm up``: a whole swarm on this machine, flown, recorded and reported.

Processes (each in its own process group, its log in ``<out>/logs/<name>.log``):

- the simulated vehicles (``swarm vehicles``, one process; skipped with ``--mavlink``),
  or with ``--autopilot arducopter-sitl`` one ArduCopter SITL per UAV (the real firmware,
  ``bridges/sitl.py``: its own instance number, home at the UAV's start, directory
  ``<out>/sitl/<agent>/`` for its eeprom.bin and dataflash logs (its console in
  ``<out>/logs/sitl-<agent>.log``), the scenario's mean wind as SIM_WIND_* parameters), its gusts
  (``swarm sitl-wind``, one process, when the scenario has any), or with ``--autopilot
  px4-sih`` one PX4 SITL with its SIH physics per UAV (``bridges/px4_sih.py``, no wind),
  and, with ``--position-source uwb``, their simulated UWB tags (``swarm sitl-tags``, one
  process),
- one MAVLink bridge per UAV (``swarm bridge mavlink --arm --takeoff ALT``),
- one agent per UAV (``swarm agent``),
- the recorder (``swarm record``; skipped with ``--no-record``),
- with ``--router`` (the default from 8 UAVs on, unless ``--mesh``) a zenoh router
  (``swarm router``) that every process connects to as a client.

Bus topology: zenoh peers on 127.0.0.1 with multicast scouting off. Without a router the
launcher's own session listens on one free port and every child ``--connect``s to it;
zenoh's gossip then introduces the peers to each other. With a router (from 8 UAVs on)
the children are zenoh clients of it instead. The launcher's session also
watches liveliness, ``state`` and ``status`` and sends ``start``/``land`` on ``ctl``.

Sequence: start the SITL instances (if any) and wait until each listens; start the
recorder, the vehicles, the agents and the bridges; wait until each is
alive (its liveliness token or 'ready' line; bounded, else an error naming it with its log
tail); wait until every vehicle is armed and airborne; send ``start``; run the scenario
duration (simulated seconds; wall time = duration / speed) with a progress bar; send
``land``; wait until all have landed; stop everything (SIGINT, SIGKILL after a timeout),
recorder last; run the report on the MCAP and print the verdict. Ctrl-C at any moment
lands, stops cleanly and still leaves a valid MCAP; a second Ctrl-C skips the landing wait.

Exit code: 0 all links held and every process behaved; 1 a link broke or a process failed;
2 bad arguments; 130 interrupted.

Modules: :mod:`~agents.launch.plan` (the configuration and every child's argv),
:mod:`~agents.launch.supervisor` (the processes and the signals), :mod:`~agents.launch.watch`
(the launcher's bus session), :mod:`~agents.launch.flight` (take-off, start gate, start,
land), :mod:`~agents.launch.verdict` (the report), :mod:`~agents.launch.console` (what is
printed), :mod:`~agents.launch.run` (:class:`Launch`, which composes them) and
:mod:`~agents.launch.cli` (the flags, :func:`main`).
"""

from agents.launch.cli import main, run_up
from agents.launch.plan import LaunchError, UpConfig

__all__ = ["LaunchError", "UpConfig", "main", "run_up"]
