"""The agent's zenoh shell: :class:`AgentRuntime` runs one :class:`AgentCore` on the bus.

Data flow (keys from :mod:`swarm.keys`; ``<me>`` is the agent's id)::

    swarm/<s>/<me>/uwb     Uwb           own raw position     (position_source "uwb")
    swarm/<s>/<me>/state   VehicleState  own bridge: yaw, and with position_source
                                         "mavlink" the position (scenario_pos_m)
    swarm/<s>/<j>/pose     Pose          the out-neighbours, attraction targets and
                                         collision candidates (the gate's, see below)
    swarm/<s>/<w>/cmd      VelocityCmd   the watchers' (their mode: CoreConfig.watchers)
    swarm/<s>/<j>/state    VehicleState  the gated candidates' coarse positions
    swarm/<s>/ctl          Control       start / hold / resume / land / emergency_stop
    swarm/<s>/<me>/alive/bridge  liveliness  the own MAVLink bridge's token
      -> swarm/<s>/<me>/cmd     VelocityCmd   every step (and zero holds by timer)
      -> swarm/<s>/<me>/pose    Pose          every step (filtered position, velocity)
      -> swarm/<s>/<me>/status  AgentStatus   ~5 Hz
      -> swarm/<s>/<me>/alive   liveliness token while running

The rules the agent follows are the core's (:mod:`agents.agent.core`); this module only
moves events between zenoh's threads and the core.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

from agents.agent.core import AgentCore, StepOutput
from agents.agent.derive import build_controller, core_config, gate_for
from agents.agent.resume import RESUME_PERIOD_NS, ResumeFile
from swarm import bus as busmod
from swarm import keys
from swarm.messages import Control, MessageError, Pose, Uwb, VehicleState, VelocityCmd, decode

__all__ = ["GATE_PERIOD_NS", "STATUS_GRACE_NS", "AgentRuntime", "agent_logger"]

log = logging.getLogger("swarm.agent")


def agent_logger(agent_id: str) -> logging.Logger:
    """The logger of one agent, ``swarm.agent.<id>``: several agents in one host process
    share its log stream, and setup_logging's tag is per process, so each line names its
    agent through the logger's name."""
    return log.getChild(agent_id)

#: How late the timer thread lets the status be before it sends it itself, ns: while
#: own samples arrive (50 Hz) the step after the due time sends it.
STATUS_GRACE_NS = 50_000_000

#: How often the worker re-decides which candidates' poses it subscribes, ns.
GATE_PERIOD_NS = 50_000_000

#: How long :meth:`AgentRuntime.close` waits for the worker's final command, s.
WORKER_JOIN_S = 1.5


class _RateLimitedLog:
    """Log at most once a second per key (bad input must not flood the log)."""

    def __init__(self, logger: logging.Logger) -> None:
        self._last: dict[str, float] = {}
        self._log = logger

    def warning(self, key: str, text: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= 1.0:
            self._last[key] = now
            self._log.warning(text, *args)


class AgentRuntime:
    """One agent on the bus, as a context manager: ``__enter__`` opens it, ``__exit__``
    closes it::

        with AgentRuntime(scenario, "uav1", BusOptions(connect=(endpoint,))) as agent:
            print("ready")
            code = agent.run(stop)  # until stop is set: 0, or 1 if the worker died

    :meth:`open` opens the bus session, declares the publishers and subscriptions, waits
    for the zenoh links to settle, declares the liveliness token and starts the worker;
    :meth:`close` has the worker send a final zero ``cmd`` (reason ``shutdown``) and a
    status, undeclares everything, closes the session and, on a clean stop, removes the
    resume file. There is no module-level state: several runtimes (agents) may run in
    one process, each with its own threads and lock, and each with its own session or
    all on one shared :class:`swarm.bus.Bus` (``bus=``, an agent host: ``swarm agent
    --ids``). A shared bus is the host's: the runtime neither opens nor closes it and
    undeclares only its own publishers, subscriptions and token. Each runtime logs as
    ``swarm.agent.<id>`` (:func:`agent_logger`). On a shared bus the subscriptions go
    through the bus's :class:`swarm.bus.Demux`: one zenoh subscription per key for all
    the host's runtimes, each sample handed to each of its subscribers in Python.

    **Threads.**

    - zenoh's subscriber threads run the ``on_*`` methods. :meth:`on_own` (own ``Uwb``),
      :meth:`on_state` (own ``VehicleState``), :meth:`on_ctl` (``Control``) and
      :meth:`on_bridge` (own bridge's liveliness) take the lock and hand the event to
      the core at once, in that thread, which also publishes what the core gives back:
      no thread hand-over on the uwb -> cmd path (a hand-over cost a wake-up, which
      showed in the p99 on two loaded cores). :meth:`on_pose` and
      :meth:`on_watcher_cmd` (needed only at the next own sample) take no lock and wake
      nobody: they stamp, decode and put into the inbox; :meth:`on_any_state` sorts the
      own state from the gated candidates' states, which go to the gate inbox.
    - the worker thread ``agent-<id>-worker`` (:meth:`_work`): zero hold commands while
      the own position is stale, the status when no step sends it, the collision
      gate's subscriptions, the resume file and, at the end, the final command.
    - the thread that opened the runtime: :meth:`run` (watches the worker until
      ``stop``), :meth:`close`.

    **The lock** (``_lock``) guards the core (after :meth:`open` every call into it is
    made holding the lock: the lock is the core's one owner), the collision gate,
    ``_pending``, ``_live`` and ``_closed``. **Re-gating happens outside it**: declaring
    or undeclaring a subscriber may wait for a running callback of the session, which
    may be waiting for the lock; so :meth:`_regate` decides under the lock and
    (un)declares after releasing it. The gated subscriptions (``_gated``) are the
    worker's alone.

    **Inboxes.**

    - ``_inbox``: neighbour poses and watchers' commands, ``(kind, key, msg, arrival_ns)``
      with ``msg`` the decoded message or the :class:`MessageError` that decoding
      raised. The lock holder moves them to ``_pending`` and, before each event and
      timer, applies to the core those that arrived no later than it, in arrival order.
    - ``_gate_inbox``: ``(candidate, scenario_pos_m, arrival_ns)`` of the gated
      candidates' states, applied to the gate by the worker (under the lock).

    ``_live``: own samples (and, with position_source ``mavlink``, own states) are
    dropped until the zenoh links have settled, so the first cmd and pose do not fall
    into the gap; controls and the bridge's liveliness count from the start (a ``start``
    must not be lost), and so do states when they are not the position source. ``_closed``:
    after the final command nothing more is published.
    """

    def __init__(
        self,
        scenario: Any,
        agent_id: str,
        bus_options: Any = None,
        *,
        bus: Any = None,
        position_source: str = "uwb",
        stale_s: float | None = None,
        own_wait_s: float | None = None,
        own_clock_rate: float | None = None,
        status_hz: float = 5.0,
        state_dir: Path | None = None,
        velocity_source: str = "filter",
    ) -> None:
        """Derive the agent from ``scenario`` (nothing opened yet). ``bus_options``: the
        :class:`swarm.bus.BusOptions` of the runtime's own session; or ``bus``: an open
        :class:`swarm.bus.Bus` shared with other runtimes, left open by :meth:`close`
        (exactly one of the two). ``state_dir``: where the :class:`ResumeFile` lives
        (None: no resume across restarts)."""
        if (bus is None) == (bus_options is None):
            raise ValueError(f"agent {agent_id}: give bus_options or a shared bus, not "
                             f"{'both' if bus is not None else 'neither'}")
        cfg = core_config(scenario, agent_id, position_source=position_source,
                          stale_s=stale_s, own_wait_s=own_wait_s, status_hz=status_hz,
                          own_clock_rate=own_clock_rate,
                          velocity_source=velocity_source)
        self.config = cfg
        self.agent_id = agent_id
        self._bus_options = bus_options
        self._core = AgentCore(config=cfg, controller=build_controller(scenario, agent_id))
        self._resume = ResumeFile(state_dir, cfg.swarm, agent_id) if state_dir is not None else None
        if self._resume is not None:
            self._core.resume_t0_ns = self._resume.load(time.time_ns())
        self.log = agent_logger(agent_id)
        self._errors = _RateLimitedLog(self.log)
        self._lock = threading.Lock()
        self._inbox: queue.SimpleQueue[tuple[str, str, Any, int]] = queue.SimpleQueue()
        self._pending: collections.deque[tuple[str, str, Any, int]] = collections.deque()
        self._gate_inbox: queue.SimpleQueue[tuple[str, Any, int]] = queue.SimpleQueue()
        self._live = False
        self._closed = False
        self._early_kinds = (("ctl", "bridge") if position_source == "mavlink"
                             else ("ctl", "state", "bridge"))
        # Collision candidates that are not out-neighbours or attraction targets are gated
        # by distance (CollisionGate): with 16 UAVs in a grid most of them are far, and their
        # 50 Hz poses were 15 of every 16 samples an agent received.
        gated_ids = [j for j in cfg.collision_ids
                     if j not in cfg.out_targets and j not in cfg.attraction_ids]
        self._gate = gate_for(scenario, gated_ids, cfg.stale_s) if gated_ids else None
        self._own_state_key = keys.agent_key(cfg.swarm, agent_id, "state")
        self._state_agents = {keys.agent_key(cfg.swarm, j, "state"): j
                              for j in (self._gate.candidates if self._gate else ())}
        self._shared_bus = bus
        # the keys of this agent's typed subscriptions (its share of a shared bus's counts)
        self._typed_keys = {keys.ctl_key(cfg.swarm), self._own_state_key,
                            keys.agent_key(cfg.swarm, agent_id, "uwb"), *self._state_agents}
        self._bus: Any = None
        self._sub: Any = None  # the bus, or on a shared bus its demux (see _open)
        self._pubs: list[Any] = []
        self._subs: list[Any] = []
        self._gated: dict[str, Any] = {}
        self._token: Any = None
        self._worker_stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_gate_ns = 0
        self._next_resume_ns = 0
        self._shut = False

    # ----------------------------------------------------------------- life cycle

    def __enter__(self) -> AgentRuntime:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def open(self) -> AgentRuntime:
        """Open the session, subscribe, settle, declare the token, start the worker.

        Raises :class:`swarm.bus.BusError` when zenoh refuses (everything opened so far
        is closed again)."""
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    def _open(self) -> None:
        cfg, sw = self.config, self.config.swarm
        self._core.boot(time.monotonic_ns())
        bus = self._bus = (self._shared_bus if self._shared_bus is not None
                           else busmod.Bus.open(self._bus_options))
        # cmd and pose are reliable (the bridge and replay must get every one) and express
        # (sent at once, not batched: small messages at 50 Hz where latency matters);
        # status is latest-wins and may drop under congestion.
        self._pub_cmd = bus.publisher(keys.agent_key(sw, self.agent_id, "cmd"),
                                      reliable=True, express=True)
        self._pub_pose = bus.publisher(keys.agent_key(sw, self.agent_id, "pose"),
                                       reliable=True, express=True)
        self._pub_status = bus.publisher(keys.agent_key(sw, self.agent_id, "status"),
                                         reliable=False)
        self._pubs = [self._pub_cmd, self._pub_pose, self._pub_status]
        subs = self._subs
        # On a shared bus (a host) the subscriptions go through its demux: one zenoh
        # subscription per key for all the host's agents (the ctl, every state, shared
        # neighbours' poses), each sample handed to each of them in Python.
        sub = self._sub = bus.demux if self._shared_bus is not None else bus
        subs.append(sub.subscribe(keys.ctl_key(sw), Control, self.on_ctl))
        if self._gate is None:
            subs.append(sub.subscribe(self._own_state_key, VehicleState, self.on_state))
        else:
            subs.append(sub.subscribe(keys.kind_glob(sw, "state"), VehicleState,
                                      self.on_any_state))
        if cfg.position_source == "uwb":
            subs.append(sub.subscribe(keys.agent_key(sw, self.agent_id, "uwb"), Uwb,
                                      self.on_own))
        subs.append(bus.subscribe_liveliness(keys.process_alive_key(sw, self.agent_id, "bridge"),
                                             self.on_bridge))
        # poses of the out-neighbours (and attraction targets) always; of the collision
        # candidates while the gate says they may come within R_c
        gate = self._gate
        for j in cfg.subscribed_ids:
            if gate is None or j not in gate.candidates:
                subs.append(sub.subscribe_raw(keys.agent_key(sw, j, "pose"), self.on_pose))
        for w in cfg.watchers:
            subs.append(sub.subscribe_raw(keys.agent_key(sw, w, "cmd"), self.on_watcher_cmd))
        if gate is not None:
            self._regate(time.monotonic_ns())
        # The first pose and cmd of a (re)started agent must not fall into the gap while
        # gossip moves its routes from a brokering peer to direct links.
        if not bus.wait_settled(quiet_s=0.3, timeout_s=3.0):
            self.log.warning("zenoh links still changing after 3 s; publishing anyway")
        with self._lock:
            self._live = True
        self._token = bus.liveliness_token(keys.alive_key(sw, self.agent_id))
        self._thread = threading.Thread(target=self._work, name=f"agent-{self.agent_id}-worker",
                                        daemon=True)
        self._thread.start()

    def run(self, stop: threading.Event) -> int:
        """Wait until ``stop`` is set: 0, or 1 at once if the worker thread ended by itself."""
        thread = self._thread
        if thread is None:
            raise RuntimeError(f"agent {self.agent_id}: run() before open()")
        while not stop.wait(0.5):
            if not thread.is_alive():
                self.log.error("worker thread ended unexpectedly")
                return 1
        return 0

    @property
    def running(self) -> bool:
        """The worker thread is alive (open and not closed)."""
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """The final zero ``cmd`` and status, every publisher, subscription and the token
        undeclared, the own session closed (a shared one is left to its host), the resume
        file removed on a clean stop. Idempotent."""
        if self._shut:
            return
        self._shut = True
        thread = self._thread
        crashed = thread is not None and not thread.is_alive()
        self._worker_stop.set()
        if thread is not None:
            thread.join(timeout=WORKER_JOIN_S)
        # Bus.undeclare already ignores what zenoh raises for an entity gone with its
        # session, so nothing is caught here.
        for handle in [*self._subs, *self._gated.values(), self._token, *self._pubs]:
            if handle is not None:
                handle.undeclare()
        self._subs, self._gated, self._token, self._pubs = [], {}, None, []
        if self._bus is not None and self._shared_bus is None:
            self._bus.close()
        if (self._resume is not None and thread is not None and not crashed
                and not thread.is_alive()):
            self._resume.remove()  # a clean stop: the next start is a new flight

    # ----------------------------------------------------------------- zenoh callbacks

    def on_own(self, key: str, msg: Uwb) -> None:
        """An own ``Uwb`` sample: a control step, in this thread."""
        self._handle_now("uwb", key, msg)

    def on_state(self, key: str, msg: VehicleState) -> None:
        """The own bridge's ``VehicleState`` (yaw, armed; the position with mavlink)."""
        self._handle_now("state", key, msg)

    def on_any_state(self, key: str, msg: VehicleState) -> None:
        """Every agent's ``VehicleState`` (with a collision gate): the own one is handled
        at once, a gated candidate's goes to the gate inbox (gating data: no wake-up)."""
        if key == self._own_state_key:
            self._handle_now("state", key, msg)
        elif key in self._state_agents:
            self._gate_inbox.put((self._state_agents[key], msg.scenario_pos_m,
                                  time.monotonic_ns()))

    def on_ctl(self, key: str, msg: Control) -> None:
        """A ground ``Control``."""
        self._handle_now("ctl", key, msg)

    def on_bridge(self, key: str, alive: bool) -> None:
        """The own MAVLink bridge's liveliness token appeared or went."""
        self._handle_now("bridge", key, alive)

    def on_pose(self, key: str, payload: bytes) -> None:
        """A neighbour's raw ``Pose``: decoded here, off the lock and the uwb -> cmd path,
        and put into the inbox."""
        self._to_inbox("pose", key, Pose, payload)

    def on_watcher_cmd(self, key: str, payload: bytes) -> None:
        """A watcher's raw ``VelocityCmd`` (its mode): into the inbox like a pose."""
        self._to_inbox("watch", key, VelocityCmd, payload)

    def _to_inbox(self, kind: str, key: str, cls: type[Any], payload: bytes) -> None:
        arrival_ns = time.monotonic_ns()
        try:
            self._inbox.put((kind, key, decode(cls, payload), arrival_ns))
        except MessageError as exc:  # counted by the lock holder, in arrival order
            self._inbox.put((kind, key, exc, arrival_ns))

    def _handle_now(self, kind: str, key: str, msg: Any) -> None:
        """Hand one event to the core in the calling (zenoh) thread, under the lock."""
        with self._lock:
            # the handling time, after any wait for the lock: the core dates the sample
            # by its sender's stamp and counts its age up to now
            handled_ns = time.monotonic_ns()
            if not self._closed and (self._live or kind in self._early_kinds):
                self._handle(kind, key, msg, handled_ns)

    # ----------------------------------------------------------------- lock held

    def _handle(self, kind: str, key: str, msg: Any, arrival_ns: int) -> None:
        """One event (lock held): the inbox up to its arrival first, then the event."""
        core = self._core
        self._apply_inbox(arrival_ns)
        gate = self._gate
        if gate is not None:
            source = core.config.position_source
            if kind == "uwb" and source == "uwb":
                gate.on_own(msg.pos_m)
            elif kind == "state" and source == "mavlink" and msg.scenario_pos_m is not None:
                gate.on_own(msg.scenario_pos_m)
        try:
            out = core.handle(kind, key, msg, arrival_ns, time.time_ns())
            if out is not None:
                self._publish_step(out, arrival_ns)
        except Exception as exc:
            core.count_invalid(key)
            self._errors.warning(key, "%s: dropped an event that failed: %r", key, exc)

    def _publish_step(self, out: StepOutput, arrival_ns: int) -> None:
        self._pub_cmd.put(out.cmd)  # the command first: it is what is waited on
        self._pub_pose.put(out.pose)
        # The status goes out right after a step, in the quiet time before the next
        # sample, not from the timer thread when a sample may be waiting for the lock.
        if self._core.status_due(arrival_ns):
            self._publish_status()

    def _publish_status(self) -> None:
        self._pub_status.put(self._core.status(time.monotonic_ns(), time.time_ns(),
                                               self._invalid_counts()))

    def _invalid_counts(self) -> dict[str, int]:
        """The bus's invalid payloads per key; of a shared bus only those on this agent's
        keys (the typed subscriptions of other agents on the same session are theirs)."""
        counts = self._bus.invalid_counts()
        if self._shared_bus is None:
            return counts
        return {k: n for k, n in counts.items() if k in self._typed_keys}

    def _apply_inbox(self, upto_ns: int) -> None:
        """Apply the inbox's poses and watchers' commands that arrived by ``upto_ns``."""
        pending, core = self._pending, self._core
        while True:
            try:
                pending.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        while pending and pending[0][3] <= upto_ns:
            kind, key, msg, arrival_ns = pending.popleft()
            what = "pose" if kind == "pose" else "cmd"
            if isinstance(msg, MessageError):  # counted on its key, as the bus counts others
                core.count_invalid(key)
                self._errors.warning(key, "%s: invalid %s dropped: %s", key, what, msg)
                continue
            try:
                if kind == "pose":
                    core.on_pose(key, msg, arrival_ns)
                else:
                    core.on_watcher_cmd(key, msg, arrival_ns)
            except Exception as exc:
                core.count_invalid(key)
                self._errors.warning(key, "%s: dropped a %s that failed: %r", key, what, exc)

    def _timers(self, now: int) -> int:
        """The timer events due at ``now`` (lock held); returns the next deadline."""
        core = self._core
        self._apply_inbox(now)
        try:
            cmd = core.tick(now, time.time_ns())
            if cmd is not None:
                self._pub_cmd.put(cmd)
            # steps publish the status (see _publish_step); without steps, the timer does
            if core.status_due(now - STATUS_GRACE_NS):
                self._publish_status()
        except Exception as exc:
            self._errors.warning("timer", "timer step failed: %r", exc)
        nxt = core.next_deadline_ns(now, STATUS_GRACE_NS)
        if self._gate is not None:
            nxt = min(nxt, self._next_gate_ns)
        return nxt

    # ----------------------------------------------------------------- the worker

    def _work(self) -> None:
        """The worker thread: timers, the gate, the resume file; then the final command."""
        mono = time.monotonic_ns
        while not self._worker_stop.is_set():
            with self._lock:
                now = mono()
                deadline = self._timers(now)
                gate_due = self._gate is not None and now >= self._next_gate_ns
                t0 = self._core.start_t0_ns
            if gate_due:
                self._next_gate_ns = now + GATE_PERIOD_NS
                try:  # (un)subscribing outside the lock: zenoh may wait on a callback
                    self._regate(now)
                except Exception as exc:
                    self._errors.warning("gate", "collision gate update failed: %r", exc)
            if t0 is not None:
                self._refresh_resume(now, t0)
            self._worker_stop.wait(min(0.05, max(0.0, (deadline - mono()) / 1e9)))
        # Shutdown: a final zero command and a status the ground can see.
        with self._lock:
            self._closed = True
            try:
                cmd, status = self._core.final(mono(), time.time_ns(),
                                               self._invalid_counts())
                self._pub_cmd.put(cmd)
                self._pub_status.put(status)
            except Exception as exc:
                self.log.error("final command failed: %r", exc)

    def _regate(self, now_ns: int) -> None:
        """Follow the collision gate: decide under the lock, (un)declare without it (see
        the class docstring). The worker's (and, before it starts, :meth:`_open`'s)."""
        gate = self._gate
        assert gate is not None
        with self._lock:
            while True:
                try:
                    j, pos_m, t_ns = self._gate_inbox.get_nowait()
                except queue.Empty:
                    break
                gate.on_state(j, pos_m, t_ns)
            needed = gate.needed(now_ns)
        gated, sw = self._gated, self.config.swarm
        for j in needed - gated.keys():
            gated[j] = self._sub.subscribe_raw(keys.agent_key(sw, j, "pose"), self.on_pose)
        for j in gated.keys() - needed:
            gated.pop(j).undeclare()

    def _refresh_resume(self, now_ns: int, t0_ns: int) -> None:
        """Rewrite the resume file once a :data:`RESUME_PERIOD_NS` while started."""
        resume = self._resume
        if resume is None or now_ns < self._next_resume_ns:
            return
        self._next_resume_ns = now_ns + RESUME_PERIOD_NS
        try:
            resume.save(t0_ns, time.time_ns())
        except OSError as exc:  # a full disk must not stop the control loop
            self._errors.warning("resume", "resume file %s: %s", resume.path, exc)
