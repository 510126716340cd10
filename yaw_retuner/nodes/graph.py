"""All four nodes (+ a monitor) in one process and one executor: the demo, the integration test, the benchmark.

Lock-step: the plant drives the loop, the other nodes run on sim time from its /clock. The graph has its
own rclpy context, so it can run beside other ROS code in the same process.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.task import Future

from .controller import Controller
from .monitor import Monitor
from .plant import Plant
from .reference import Reference
from .tuner import Tuner

__all__ = ["GraphConfig", "Graph"]

EXECUTORS = ("events", "single")


SPIN_CHUNK_S = 0.05        # Graph.run's stretches in the executor's own loop, between its timeout checks


@dataclass
class GraphConfig:
    duration_s: float = 60.0
    mode: str = "lockstep"
    plant: dict = field(default_factory=dict)          # parameter overrides per node
    reference: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    tuner: dict | None = field(default_factory=dict)   # None: no tuner in the graph
    monitor: bool = True
    executor: str = "events"
    record: str | None = None                          # bag directory to record into (None: no recorder)
    log_level: str = "info"                            # of the nodes' loggers: debug, info, warn, error
    domain_id: int | None = None                       # the graph's ROS_DOMAIN_ID (None: the environment's)


def _overrides(values: dict, sim_time: bool) -> list[Parameter]:
    params = [Parameter(k, value=v) for k, v in values.items()]
    if sim_time:
        params.append(Parameter("use_sim_time", value=True))
    return params


class Graph:
    """Context manager: builds the nodes on enter, destroys them and the context on exit."""

    def __init__(self, cfg: GraphConfig) -> None:
        if cfg.log_level not in ("debug", "info", "warn", "error", "fatal"):
            raise ValueError(f"log_level must be debug, info, warn, error or fatal, got {cfg.log_level!r}")
        if cfg.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {cfg.executor!r}")
        if cfg.domain_id is not None and not (isinstance(cfg.domain_id, int) and 0 <= cfg.domain_id <= 232):
            raise ValueError(f"domain_id must be an integer in [0, 232], got {cfg.domain_id!r}")
        self.cfg = cfg
        self.nodes: dict = {}
        self.wall_s = 0.0

    def __enter__(self) -> "Graph":
        cfg = self.cfg
        self.context = Context()
        rclpy.init(args=["--ros-args", "--log-level", cfg.log_level], context=self.context,
                   domain_id=cfg.domain_id, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        try:
            sim = cfg.mode == "lockstep"
            kw = {"context": self.context}
            self.nodes["reference"] = Reference(parameter_overrides=_overrides(
                {"mode": cfg.mode, **cfg.reference}, sim), **kw)
            self.nodes["controller"] = Controller(parameter_overrides=_overrides(
                {"mode": cfg.mode, "state_dir": "", **cfg.controller}, sim), **kw)   # keeps no gains unless asked
            if cfg.tuner is not None:
                self.nodes["tuner"] = Tuner(parameter_overrides=_overrides({"state_dir": "", **cfg.tuner}, sim),
                                            **kw)   # keeps nothing it learns unless asked
            if cfg.record is not None:
                from .recorder import Recorder
                self.nodes["recorder"] = Recorder(parameter_overrides=_overrides({"path": str(cfg.record)}, sim), **kw)
            if cfg.monitor:
                self.nodes["monitor"] = Monitor(parameter_overrides=_overrides({}, sim), **kw)
            listeners = 1 + (cfg.tuner is not None) + (cfg.record is not None) + cfg.monitor
            self.nodes["plant"] = Plant(parameter_overrides=_overrides(
                {"mode": cfg.mode, "duration_s": float(cfg.duration_s), "wait_subscribers": listeners,
                 "wait_steer_subscribers": listeners, **cfg.plant}, False), **kw)
            if cfg.executor == "events":
                from rclpy.experimental import EventsExecutor
                self.executor = EventsExecutor(context=self.context)
            else:
                self.executor = SingleThreadedExecutor(context=self.context)
            for name, n in self.nodes.items():
                if name != "plant":
                    self.executor.add_node(n)
            # Latched topics: a listener matched late would see only the newest value, so wait (without
            # spinning, so the plant cannot start yet) until each has matched its listeners.
            quiet = (cfg.record is not None) + cfg.monitor
            self._wait_matched([(self.nodes["controller"].pub_gains, quiet + (cfg.tuner is not None)),
                                (self.nodes["plant"].pub_theta, quiet + 1)])     # + the reference (the driver)
            self._deliver_latched()
            self.executor.add_node(self.nodes["plant"])
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _deliver_latched(self, timeout_s: float = 10.0) -> None:
        """Spin the nodes but the plant (it cannot start) until the latched values have arrived where the loop
        reads them: the driver's road and speed, the controller's gains at the tuner. Matched is not delivered:
        on a fast machine a lock-step loop ran 250 samples before the tuner heard the controller's gains, and its
        first window was then applied where hysteresis keeps the gains (a drive differed from its repeat)."""
        reference, tuner = self.nodes["reference"], self.nodes.get("tuner")
        t0 = time.perf_counter()
        while reference.theta_messages == 0 or (tuner is not None and tuner.core.probation.current is None):
            self.executor.spin_once(timeout_sec=0.01)
            if time.perf_counter() - t0 > timeout_s:
                raise TimeoutError(f"the graph's latched values were not delivered within {timeout_s:g} s")

    @staticmethod
    def _wait_matched(pairs, timeout_s: float = 10.0) -> None:
        t0 = time.perf_counter()
        while any(pub.get_subscription_count() < n for pub, n in pairs):
            if time.perf_counter() - t0 > timeout_s:
                raise TimeoutError("the graph's nodes did not discover each other within "
                                   f"{timeout_s:g} s (is ROS_AUTOMATIC_DISCOVERY_RANGE set to LOCALHOST?)")
            time.sleep(0.002)

    def run(self, wall_timeout_s: float | None = None) -> float:
        """Spin until the plant has run `duration_s` of (sim) time; returns the wall time taken.

        The executor runs in its own loop in stretches of SPIN_CHUNK_S, between which the wall timeout is checked: a
        Python-level spin_once per callback made the ping-pong 1.2-1.6x slower (2026-12-24). The EventsExecutor
        (rclpy 7) ends such a stretch at its timeout only while idle, and without a timeout runs no timers while
        idle: a steady-clock timer ends a busy stretch, the timeout an idle one, the plant's finish either."""
        plant = self.nodes["plant"]
        chunk: list[Future] = [Future()]

        def end_chunk(*_) -> None:
            if not chunk[0].done():
                chunk[0].set_result(None)

        timer = plant.create_timer(SPIN_CHUNK_S, end_chunk, clock=Clock(clock_type=ClockType.STEADY_TIME))
        plant.done.add_done_callback(end_chunk)
        t0 = time.perf_counter()
        try:
            while not plant.finished:
                chunk[0] = Future()
                self.executor.spin_until_future_complete(chunk[0], timeout_sec=SPIN_CHUNK_S)
                if wall_timeout_s is not None and time.perf_counter() - t0 > wall_timeout_s:
                    raise TimeoutError(f"the loop did not reach {self.cfg.duration_s} s within {wall_timeout_s} s "
                                       f"of wall time (at sample {plant.k})")
        finally:
            plant.destroy_timer(timer)
        self.wall_s = time.perf_counter() - t0
        self.spin_for(0.1)                   # deliver what is in flight (the last steer, gains, status)
        return self.wall_s

    def spin_for(self, wall_s: float) -> None:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < wall_s:
            self.executor.spin_once(timeout_sec=0.01)

    def __exit__(self, *exc) -> None:
        ex = getattr(self, "executor", None)
        for n in self.nodes.values():
            if ex is not None:
                ex.remove_node(n)
            n.destroy_node()
        if ex is not None:
            ex.shutdown()
        rclpy.try_shutdown(context=self.context)
