"""One ``swarm up`` run: :class:`Launch` composes the plan, the supervisor, the bus watch,
the flight, the verdict and the console (the sequence is in the package docstring)."""

from __future__ import annotations

import time
from typing import IO, TYPE_CHECKING, Any

from agents.launch.console import LaunchConsole
from agents.launch.flight import Flight, FlightTimeouts
from agents.launch.plan import LaunchError, Planner, RunPaths, UpConfig, free_tcp_port
from agents.launch.supervisor import ChildError, Proc, StopSignals, Supervisor
from agents.launch.verdict import all_held, own_verdict, report_verdict
from agents.launch.watch import SwarmWatch, launcher_bus_options

if TYPE_CHECKING:
    from bridges.sitl import InstanceLease

__all__ = ["Launch"]


class Launch:
    """One ``swarm up`` run; :meth:`run` returns the exit code.

    ``out``/``err``: streams in place of stdout/stderr (see :class:`LaunchConsole`).
    """

    def __init__(self, cfg: UpConfig, *, out: IO[str] | None = None,
                 err: IO[str] | None = None) -> None:
        from swarm.config import load_scenario

        self.cfg = cfg
        self.scenario = load_scenario(cfg.scenario)
        self.ids = self.scenario.ids
        self.swarm = self.scenario.swarm
        self.duration_s = float(cfg.duration_s if cfg.duration_s is not None
                                else self.scenario.duration_s)
        self.paths = RunPaths.of(cfg.out_dir)
        self.keys_dir = self.paths.keys_dir
        self.planner = Planner(cfg, self.scenario, self.paths)
        self.position_source = self.planner.position_source
        self.console = LaunchConsole(json_out=cfg.json, out=out, err=err)
        self.supervisor = Supervisor(self.paths.logs_dir)
        self.signals = StopSignals()
        self.watch = SwarmWatch(self.scenario, speed=cfg.speed)
        self.failures: list[str] = []
        self.flight = Flight(self.scenario, speed=cfg.speed, duration_s=self.duration_s,
                             watch=self.watch, supervisor=self.supervisor, console=self.console,
                             signals=self.signals, failures=self.failures)

    @property
    def procs(self) -> list[Proc]:
        return self.supervisor.procs

    @property
    def sitl_lease(self) -> InstanceLease | None:
        return self.planner.sitl_lease

    def plan(self, endpoint: str) -> None:
        """Build the process list (not started yet)."""
        self.supervisor.add(self.planner.plan(endpoint))
        if self.cfg.foxglove is not None:
            from logs.foxglove_live import parse_endpoint

            host, port = parse_endpoint(self.cfg.foxglove)
            self.console.say(f"Foxglove: open ws://{host}:{port}"
                             f"{' (controls allowed)' if self.cfg.allow_control else ''}")

    # ---- the whole run ----------------------------------------------------------------
    def run(self) -> int:
        paths = self.paths
        paths.out_dir.mkdir(parents=True, exist_ok=True)
        paths.logs_dir.mkdir(parents=True, exist_ok=True)
        (paths.out_dir / "scenario.toml").write_text(self.scenario.source_text, encoding="utf-8")
        timeouts = FlightTimeouts.of(self.cfg, self.scenario)
        self.signals.install()
        endpoint = f"{'tls' if self.cfg.secure else 'tcp'}/127.0.0.1:{free_tcp_port()}"
        self.signals.armed = True
        try:
            self._up_and_fly(endpoint, timeouts)
        except KeyboardInterrupt:
            self.signals.event.set()
        except (ChildError, LaunchError, ValueError, OSError) as err:
            self.failures.append(str(err))
            self.console.error(err)
        finally:
            self.signals.armed = False
            self.watch.flying = False
            try:
                self.flight.land(timeouts.land_s)
            finally:
                self._stop_everything()
                self.signals.restore()
        if self.signals.is_set():
            self.console.say("interrupted: landed and stopped")
        verdict = self._verdict()
        held = all_held(verdict)
        code = 130 if self.signals.is_set() else 1 if self.failures or not held else 0
        self.console.result(
            verdict, code, failures=self.failures, interrupted=self.signals.is_set(),
            out_dir=paths.out_dir, logs_dir=paths.logs_dir,
            mcap_path=paths.mcap_path if self.cfg.record else None,
            report_dir=paths.report_dir if self.cfg.record else None)
        return code

    def _up_and_fly(self, endpoint: str, timeouts: FlightTimeouts) -> None:
        """Keys, bus, processes, take-off, start gate, the flight (landing is separate)."""
        n = len(self.ids)
        keys_dir = self.paths.keys_dir
        if self.cfg.secure:
            from swarm import security

            security.init_keys(keys_dir, swarm=self.swarm, agents=self.ids,
                               grounds=("ground",), routers=("router",), sims=("sim",),
                               force=True)
        if self.cfg.router:
            self.supervisor.start_router(self.planner.router(endpoint))
            listen, connect = (), (endpoint,)
        else:
            listen, connect = (endpoint,), ()
        self.watch.open(launcher_bus_options(secure=self.cfg.secure, keys_dir=keys_dir,
                                             listen=listen, connect=connect))
        self.plan(endpoint)
        self.console.say(f"starting {len(self.procs)} processes for {n} UAVs "
                         f"({self.planner.backend_text()}, "
                         f"speed {self.cfg.speed:g}x, bus {endpoint}); logs in "
                         f"{self.paths.logs_dir}")
        t0 = time.monotonic()
        backend = self.planner.sitl_backend  # None: no SITL instance to wait for
        self.supervisor.start_all(self.signals, sitl_what=backend.ready_what if backend else "")
        self.supervisor.wait_up(timeouts.start_s, pump=self.watch.pump, alive=self.watch.alive,
                                signals=self.signals)
        self.console.say(f"all {len(self.procs)} processes up in {time.monotonic() - t0:.1f} s; "
                         "taking off")
        self.flight.wait_airborne(timeouts.takeoff_s)
        self.flight.wait_start_gate(self.cfg.start_gate_timeout_s)
        self.console.say(f"all {n} airborne; flying {self.duration_s:g} s of scenario "
                         f"({self.duration_s / self.cfg.speed:.1f} s wall)")
        self.flight.fly()

    def _stop_everything(self) -> None:
        # The processes (in order, see Supervisor.stop_everything), then the SITL
        # instance numbers go back; the launcher's session closes last.
        self.supervisor.stop_everything(self.failures)
        self.planner.release()
        self.watch.close()

    def _verdict(self) -> dict[str, Any] | None:
        """The run's verdict (None: nothing was flown or recorded); a failure noted."""
        mcap_path = self.paths.mcap_path
        try:
            if self.cfg.record and self.supervisor.started("recorder") and not mcap_path.is_file():
                raise LaunchError(f"the recorder left no MCAP at {mcap_path}")
            if self.watch.stats.started_mono_s is not None or mcap_path.is_file():
                if not self.cfg.record:
                    return own_verdict(self.watch.stats)
                return report_verdict(self.paths, self.console.say)
        except LaunchError as err:
            self.failures.append(str(err))
            self.console.error(err)
        return None
