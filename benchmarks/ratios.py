"""Benchmark: the project's speed figures as ratios to references measured in the same run. Not a test.

    .venv/bin/python benchmarks/ratios.py [--seconds 2] [--sim-seconds 32] [--rounds 5] [--wall-pairs 8]
                                          [--windows 60] [--graybox-windows 20] [--cars 4] [--car-windows 32]
                                          [--json results/benchmarks/ratios.json]

Machines differ about 4x from day to day, and this one drifted 2x within minutes: only figures taken side by
side compare. In one run, one torch thread, graphs on their own ROS_DOMAIN_ID (--domain):
- the bare rclpy ping-pong: two nodes in one EventsExecutor spinning in its own loop (as `Graph.run` spins the
  lock-step graphs), a message and its answer (round trips/s): the middleware's own limit, the reference of the
  lock-step loops;
- lock-step steps/s of the paper's twin and of the demo's car (core.scenario), each with and without the
  tuner, against the ping-pong; and the car's wall time against the twin's, both with the tuner, in `--wall-pairs`
  pairs run one right after the other (the median of the pairs' ratios);
- the car's graph's messages alone (`message_pattern`: its topics, types, QoS and raw subscriptions, each sample's
  messages as the graph sends them, no computation), with and without the tuner listening: the loop's own
  ceiling on this middleware, and the share of it the graph reaches; and the fewest messages any lock-step loop
  of these nodes needs (the yaw rate to the controller, the steer back, both heard by the tuner);
  each loop beside its own ping-pong (`--seconds`), in `--rounds` rounds: the median of the pairs' ratios;
- the lock-step target's budget: the time a sample may take at 0.6x the ping-pong, what the fewest messages with
  the tuner leave of it, and the work no loop can do without (`sample_work_us`: the car's step on floats, the PI,
  the tuner buffering the sample), and the ratio the fewest messages reach with that work added;
- the networks, one window at a time, p50: the E1 WaveNet's NumPy fast path (the reference); the E3 WaveNet
  as the tuner calls it (one pass: its estimate only starts the refinement) on its fast path and on its
  PyTorch path; the E3 network alone as `predict` runs it (the window and its mirror image, a batch of two);
  the matrix-product floor of each (the E3 WaveNet's matmuls alone, same shapes, batch of one and of two);
- the E3 tuner's whole decision in steady driving, as the node makes it (`steady_decisions`: `--cars` steady
  cars of the family, the actuator told, the tyres named, each car's `--car-windows` consecutive windows fed
  sample by sample; the first windows and every 11th decided in full, the others warm), p50, against the
  extended gray-box (`car_graybox_fit`, every latency) on the same windows in turn, p50; with the kp and Ti
  errors against R of the true cars;
- the full decision of a window alone (`WindowTuner.judge`, no history: the network, the refinement, R; the
  tyres named, each window's own, and before they are named, both fitted), p50, against the gray-box on the
  same windows; the decision's parts (network, refinement on the linear car and on both tyre models, the rule
  with its gradient) and its unit, one simulation of the car over a window: both, counted in that unit.
Targets (the issue of the fast tuner): decision >= 100x faster than the gray-box; E3 fast path <= 1.5x the E1
fast path and <= 4x its floor; lock-step with the tuner on the car >= 0.6x the ping-pong; the car's graph
<= 1.2x the twin's wall time.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import struct
import time
from dataclasses import replace

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def p50_ms(f, repeat: int) -> float:
    f()                                                         # warm (plans, caches)
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t))


def interleaved_p50_ms(calls: dict, repeat: int) -> dict:
    """p50 [ms] of each call, the calls taken in turn `repeat` times: each figure and its reference see the same
    moments of the machine (whose speed drifted 2x within minutes on 2026-12-24)."""
    for f in calls.values():
        f()                                                     # warm (plans, caches)
    t: dict[str, list] = {k: [] for k in calls}
    for _ in range(repeat):
        for k, f in calls.items():
            t0 = time.perf_counter()
            f()
            t[k].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in t.items()}


def ping_pong(seconds: float) -> float:
    """Round trips/s of two nodes answering each other in one EventsExecutor."""
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    from std_msgs.msg import Int64
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        a, b = rclpy.create_node("ping", context=ctx), rclpy.create_node("pong", context=ctx)
        ping, pong = a.create_publisher(Int64, "/bench/ping", 10), b.create_publisher(Int64, "/bench/pong", 10)
        count = [0]

        def answer(m):
            pong.publish(m)

        def again(m):
            count[0] += 1
            ping.publish(Int64(data=m.data + 1))

        b.create_subscription(Int64, "/bench/ping", answer, 10)
        a.create_subscription(Int64, "/bench/pong", again, 10)
        ex = EventsExecutor(context=ctx)
        ex.add_node(a)
        ex.add_node(b)
        t0 = time.perf_counter()
        while b.count_subscribers("/bench/pong") == 0 or a.count_subscribers("/bench/ping") == 0:
            ex.spin_once(timeout_sec=0.01)
            if time.perf_counter() - t0 > 10:
                raise TimeoutError("the ping-pong nodes did not see each other")
        ping.publish(Int64(data=0))
        t0, n0 = time.perf_counter(), count[0]
        stop = Future()                          # the executor's own loop, ended by a steady timer, as Graph.run
        timer = a.create_timer(seconds, lambda: None if stop.done() else stop.set_result(True),
                               clock=Clock(clock_type=ClockType.STEADY_TIME))
        ex.spin_until_future_complete(stop, timeout_sec=seconds)
        a.destroy_timer(timer)
        rate = (count[0] - n0) / (time.perf_counter() - t0)
        ex.shutdown()
        a.destroy_node()
        b.destroy_node()
        return rate
    finally:
        rclpy.try_shutdown(context=ctx)


def message_pattern(samples: int, tuner: bool = True, fewest: bool = False) -> float:
    """Steps/s of the lock-step graph's messages alone: the plant's, the reference's, the controller's and the
    tuner's topics, types, QoS and raw subscriptions, each sample's messages as the car's graph sends them (the
    yaw rate and the speed, /clock every 5 samples, the reference 10 samples ahead of /clock, the steer once the
    sample and its request are in; the tuner listening to the yaw rate, the speed and the steer), and nothing
    else: no model, no PI, no tuner, no driver. The loop's own ceiling on this middleware.

    `fewest`: the fewest messages a lock-step loop of these nodes can do with, whatever their interfaces: the yaw
    rate heard by the controller, the steer answering it heard by the plant (a round trip of the ping-pong), and,
    with the tuner, both heard by the tuner too (it pairs them); no speed, no reference, no /clock."""
    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.clock import Clock, ClockType
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock as ClockMsg
    from sensor_msgs.msg import Imu, JointState
    from yaw_retuner.nodes.common import QOS_CLOCK, QOS_COMMAND, QOS_SENSOR, TOPICS, deep, named_vector
    from yaw_retuner.nodes.fastcdr import CdrWriter
    stamp_of = struct.Struct("<iI").unpack_from
    ts_ns, every, ahead = 20_000_000, 5, 10
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        names = ("plant", "reference", "controller") + (("tuner",) if tuner else ())
        nodes = {n: rclpy.create_node(f"pattern_{n}", context=ctx) for n in names}
        plant, ref, ctl = nodes["plant"], nodes["reference"], nodes["controller"]
        pub_y = plant.create_publisher(Imu, TOPICS["yaw_rate"], QOS_SENSOR)
        pub_v = plant.create_publisher(TwistStamped, TOPICS["speed"], QOS_SENSOR)
        pub_c = plant.create_publisher(ClockMsg, TOPICS["clock"], QOS_CLOCK)
        pub_r = ref.create_publisher(TwistStamped, TOPICS["reference"], QOS_COMMAND)
        pub_u = ctl.create_publisher(JointState, TOPICS["steer"], QOS_COMMAND)
        imu, twist = Imu(), TwistStamped()
        y_bytes = CdrWriter(imu, "header.stamp", ("angular_velocity.z", "angular_velocity_covariance[8]"))
        v_bytes = CdrWriter(twist, "header.stamp", ("twist.linear.x",))
        r_bytes = CdrWriter(twist, "header.stamp", ("twist.angular.z",))
        u_bytes = CdrWriter(named_vector(0, ("steer",), (0.0,)), "header.stamp", ("position[0]",))
        c_bytes = CdrWriter(ClockMsg(), "clock")
        state = {"k": 0, "sent": 0, "requests": set(), "done": Future()}

        def sample():
            k = state["k"]
            if not fewest and k % every == 0:
                pub_c.publish(c_bytes(k * ts_ns))
            pub_y.publish(y_bytes(k * ts_ns, 0.0, 1e-6))
            if not fewest:
                pub_v.publish(v_bytes(k * ts_ns, 20.0))

        def on_steer(raw):
            sec, nsec = stamp_of(raw, 4)
            if sec * 1_000_000_000 + nsec == state["k"] * ts_ns:
                state["k"] += 1
                if state["k"] >= samples:
                    state["done"].set_result(True)
                else:
                    sample()

        def on_clock(raw):
            sec, nsec = stamp_of(raw, 4)
            k = (sec * 1_000_000_000 + nsec) // ts_ns
            while state["sent"] <= k + ahead:
                pub_r.publish(r_bytes(state["sent"] * ts_ns, 0.01))
                state["sent"] += 1

        def on_request(raw):
            sec, nsec = stamp_of(raw, 4)
            state["requests"].add(sec * 1_000_000_000 + nsec)

        def on_yaw(raw):
            sec, nsec = stamp_of(raw, 4)
            stamp = sec * 1_000_000_000 + nsec
            if fewest:
                pub_u.publish(u_bytes(stamp, 0.0))
            elif stamp in state["requests"]:
                state["requests"].discard(stamp)
                pub_u.publish(u_bytes(stamp, 0.0))

        def heard(raw):
            stamp_of(raw, 4)

        plant.create_subscription(JointState, TOPICS["steer"], on_steer, QOS_COMMAND, raw=True)
        ctl.create_subscription(Imu, TOPICS["yaw_rate"], on_yaw, deep(QOS_SENSOR, 50), raw=True)
        if not fewest:
            ref.create_subscription(ClockMsg, TOPICS["clock"], on_clock, QOS_CLOCK, raw=True)
            ctl.create_subscription(TwistStamped, TOPICS["reference"], on_request, QOS_COMMAND, raw=True)
            ctl.create_subscription(TwistStamped, TOPICS["speed"], heard, QOS_SENSOR, raw=True)
        if tuner:
            tun = nodes["tuner"]
            for t, topic, qos in ((Imu, "yaw_rate", QOS_SENSOR), (JointState, "steer", QOS_COMMAND),
                                  (TwistStamped, "speed", QOS_SENSOR))[:2 if fewest else 3]:
                tun.create_subscription(t, TOPICS[topic], heard, deep(qos), raw=True)
        ex = EventsExecutor(context=ctx)
        for n in nodes.values():
            ex.add_node(n)
        listeners = 2 if tuner else 1
        t0 = time.perf_counter()
        while (pub_y.get_subscription_count() < listeners or pub_u.get_subscription_count() < listeners
               or not fewest and (pub_r.get_subscription_count() < 1 or pub_c.get_subscription_count() < 1)):
            ex.spin_once(timeout_sec=0.01)
            if time.perf_counter() - t0 > 10:
                raise TimeoutError("the pattern's nodes did not see each other")
        if not fewest:
            pub_c.publish(c_bytes(0))                   # the first requests, then the loop
            for _ in range(20):
                ex.spin_once(timeout_sec=0.01)
        chunk = [Future()]
        timer = plant.create_timer(0.05, lambda: None if chunk[0].done() else chunk[0].set_result(None),
                                   clock=Clock(clock_type=ClockType.STEADY_TIME))
        state["done"].add_done_callback(lambda _: None if chunk[0].done() else chunk[0].set_result(None))
        t0 = time.perf_counter()
        sample()
        while not state["done"].done():
            chunk[0] = Future()
            ex.spin_until_future_complete(chunk[0], timeout_sec=0.05)
            if time.perf_counter() - t0 > 120:
                raise TimeoutError(f"the pattern stalled at sample {state['k']}")
        rate = samples / (time.perf_counter() - t0)
        plant.destroy_timer(timer)
        ex.shutdown()
        for n in nodes.values():
            n.destroy_node()
        return rate
    finally:
        rclpy.try_shutdown(context=ctx)


def sample_work_us(scenario, predictor, repeat: int = 4800) -> dict:
    """µs per sample of the work no lock-step loop of the scenario can do without, p50 of 20 batches: the plant
    node's car stepped on floats (`core.car.Cars`, as the node steps it, with its reading), the PI step, and the
    tuner buffering the sample's speed, steer and yaw rate (`WindowTuner.add`, samples that complete no window)."""
    from yaw_retuner.core.car import Cars
    from yaw_retuner.core.pi import PIController
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    cars = Cars(scenario.plant.plants(), scenario.plant.params())
    pi = PIController(0.1, 0.3, scenario.plant.ts_s)
    n = repeat // 20
    u = (0.01 * np.sin(0.05 * np.arange(n))).tolist()

    def batch(f, fresh=lambda: None):
        t = []
        for _ in range(20):
            state = fresh()
            t0 = time.perf_counter()
            for k in range(n):
                f(k, state)
            t.append((time.perf_counter() - t0) / n)
        return 1e6 * float(np.median(t))

    def car(k, _):
        cars.measured()
        cars.step(u[k])

    def buffered(k, tuner):
        t = k * 20_000_000
        tuner.add(t, "v", 20.0)
        tuner.add(t, "u", u[k])
        tuner.add(t, "y", u[k])

    assert n < predictor.window                    # no batch completes a window
    return {"car_step_us": batch(car), "pi_step_us": batch(lambda k, _: pi.step(u[k])),
            "tuner_buffer_us": batch(buffered, lambda: WindowTuner(predictor, TunerSettings(apply_mode="log_only")))}


def lockstep(scenario, seconds: float, tuner: bool) -> tuple[float, float]:
    """(steps/s, wall s) of the scenario's graph in lock-step for `seconds` of sim time, no monitor."""
    from yaw_retuner.nodes.graph import Graph, GraphConfig
    cfg = GraphConfig(duration_s=seconds, monitor=False, log_level="error",
                      reference={"profile": "random", "seed": 1, "max_lateral_accel": 0.4},
                      **scenario.graph(plant={"events": scenario.event_lines(seconds), "seed": 1},
                                       tuner={} if tuner else None))
    with Graph(cfg) as g:
        wall = g.run(wall_timeout_s=600)
        return g.nodes["plant"].k / wall, wall


def matmul_floor(net, batch: int = 1):
    """A call doing the matrix products of `batch` windows through a NumPy WaveNet's layers, nothing else."""
    nets = net.nets
    work = []
    for n in nets:
        t = n.length
        for i, (_, _, _, w) in enumerate(n.convs):
            work.append((w, np.ones((batch, w.shape[1], t), np.float32),
                         np.empty((batch, w.shape[0], t), np.float32)))
            if i:
                r = n.rs[i - 1]
                work.append((r, np.ones((batch, r.shape[1], t), np.float32),
                             np.empty((batch, r.shape[0], t), np.float32)))

    def run():
        for w, x, out in work:
            np.matmul(w, x, out=out)
    return run


def decision_parts(e3, u, y, v, windows: int) -> dict:
    """The decision's parts, p50 over the windows (actuator told: 20 ms, d = 1), and its unit: one simulation
    of the sampled car over a window with the initial state projected out (`car_residual`, what every
    refinement step and every gray-box evaluation computes once per car)."""
    from yaw_retuner.identification.graybox import car_refine, car_residual
    from yaw_retuner.identification.information import rule_with_gradient
    from yaw_retuner.retuner.tuner import network_estimate
    parts: dict[str, list] = {k: [] for k in ("network_ms", "refine_linear_ms", "refine_both_tyres_ms",
                                              "rule_with_gradient_ms", "one_simulation_ms")}
    for i in range(windows):
        sp = float(v[i])
        theta = network_estimate(e3, u[i], y[i], sp, start_only=True)[2]
        start = (theta["mu"], theta["mass_delta"], 0.02)
        parts["network_ms"].append(p50_ms(lambda: network_estimate(e3, u[i], y[i], sp, start_only=True), 3))
        parts["refine_linear_ms"].append(p50_ms(lambda: car_refine(u[i], y[i], sp, 1, start, lag=0.02,
                                                                   iterations=2), 3))
        parts["refine_both_tyres_ms"].append(p50_ms(lambda: car_refine(u[i], y[i], sp, 1, start, lag=0.02,
                                                                       iterations=2, tyres="either"), 3))
        parts["rule_with_gradient_ms"].append(p50_ms(lambda: rule_with_gradient(start[0], start[1], sp, 0.02, 1), 3))
        parts["one_simulation_ms"].append(p50_ms(lambda: car_residual(u[i], y[i], sp, 1, start), 3))
    return {k: float(np.median(t)) for k, t in parts.items()}


def steady_decisions(e3, cals, cars: int, windows: int) -> dict:
    """The tuner's decision in steady driving, as the node makes it: `cars` cars of the family (μ, ΔM, speed
    drawn, the actuator told: 20 ms, d = 1; every other car on Pacejka tyres, named), each a fresh tuner of the
    default settings fed `windows` consecutive windows sample by sample (`WindowTuner.add`: speed, steer, yaw
    rate), each decision timed as the call that completes its window, and the extended gray-box
    (`car_graybox_fit`, every latency) on the same window right after it; before that, the same tuner
    deciding every window in full (`warm_windows` 0) on the same windows. The first windows of a car are
    decided in full (the told actuator is confirmed over `learn_min_windows`), then warm (`warm_windows`),
    then in full again."""
    from yaw_retuner.core.car import Plants
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.rule import tune_plants
    from yaw_retuner.identification.graybox import car_graybox_fit
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    rng = np.random.default_rng(5)
    rows = []
    for car in range(cars):
        mu, dm, v = float(rng.uniform(0.4, 1.0)), float(rng.uniform(0, 300)), float(rng.uniform(12, 30))
        pacejka = car % 2 == 1
        w = generate_e3(windows, seed=300 + car, spec=E3Spec(
            mu_range=(mu, mu), mass_delta_range=(dm, dm), speed_range=(v, v), actuator_lag_range=(0.02, 0.02),
            sensor_delays=(1,), pacejka_fraction=float(pacejka)))
        truth = tune_plants(Plants.make(mu, dm, v, 0.02, 1))
        settings = TunerSettings(apply_mode="log_only", actuator_lag=0.02, sensor_delay=1,
                                 tyres="pacejka" if pacejka else "linear")
        n = w["u"].shape[1]

        def drive(tuner):
            """Each window's decision (seconds, result) as the tuner's add completes it."""
            for i in range(windows):
                for k in range(n):
                    t = (i * n + k) * 20_000_000
                    tuner.add(t, "v", v)
                    tuner.add(t, "u", float(w["u"][i, k]))
                    if k < n - 1:
                        tuner.add(t, "y", float(w["y"][i, k]))
                t0 = time.perf_counter()
                r = tuner.add(t, "y", float(w["y"][i, -1]))
                yield i, time.perf_counter() - t0, r

        # the same tuner deciding every window in full; then the tuner, the gray-box on each window in turn
        fulls = list(drive(WindowTuner(e3, replace(settings, warm_windows=0), cals)))
        for (i, decision, r), (_, in_full, full) in zip(drive(WindowTuner(e3, settings, cals)), fulls):
            t0 = time.perf_counter()
            car_graybox_fit(w["u"][i], w["y"][i], v)
            fit = time.perf_counter() - t0
            rows.append((decision, fit, bool(r.plant and "warm" in r.plant), r.reason is None, pacejka,
                         r.kp / truth.kp[0] - 1, r.ti / truth.ti[0] - 1, in_full, full.reason is None,
                         full.kp / truth.kp[0] - 1, full.ti / truth.ti[0] - 1))
    dec, fit, warm, ok, pac, _, _, dec_full, ok_full = (np.array([row[j] for row in rows]) for j in range(9))
    err = np.array([row[5:7] for row in rows if row[3]])
    err_full = np.array([row[9:] for row in rows if row[8]])
    warm, pac = warm.astype(bool), pac.astype(bool)
    return {"windows": len(rows), "cars": cars, "warm_share": float(warm.mean()),
            "accepted_share": float(ok.astype(bool).mean()),
            "decision_ms_p50": float(1e3 * np.median(dec)), "graybox_ms_p50": float(1e3 * np.median(fit)),
            "graybox_over_decision": float(np.median(fit) / np.median(dec)),
            "warm_ms_p50": float(1e3 * np.median(dec[warm])) if warm.any() else None,
            "full_ms_p50": float(1e3 * np.median(dec[~warm])) if (~warm).any() else None,
            "warm_linear_ms_p50": float(1e3 * np.median(dec[warm & ~pac])) if (warm & ~pac).any() else None,
            "warm_pacejka_ms_p50": float(1e3 * np.median(dec[warm & pac])) if (warm & pac).any() else None,
            "kp_rms_pct": float(100 * np.sqrt(np.mean(err[:, 0] ** 2))),
            "ti_rms_pct": float(100 * np.sqrt(np.mean(err[:, 1] ** 2))),
            "every_window_in_full": {
                "decision_ms_p50": float(1e3 * np.median(dec_full)),
                "accepted_share": float(ok_full.astype(bool).mean()),
                "kp_rms_pct": float(100 * np.sqrt(np.mean(err_full[:, 0] ** 2))),
                "ti_rms_pct": float(100 * np.sqrt(np.mean(err_full[:, 1] ** 2)))}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds of each ping-pong (one beside each loop)")
    ap.add_argument("--sim-seconds", type=float, default=32.0, help="sim time of each lock-step run")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the loops, each beside its own ping-pong")
    ap.add_argument("--wall-pairs", type=int, default=8, help="the twin's and the car's graphs run one right after "
                    "the other, for their wall times")
    ap.add_argument("--windows", type=int, default=60, help="windows for the network and the decision")
    ap.add_argument("--graybox-windows", type=int, default=20, help="of those, how many the gray-box fits")
    ap.add_argument("--cars", type=int, default=4, help="steady cars for the decision in steady driving")
    ap.add_argument("--car-windows", type=int, default=32, help="consecutive windows of each steady car")
    ap.add_argument("--domain", type=int, default=96, help="ROS_DOMAIN_ID of the graphs (default 96)")
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args()
    if min(a.cars, a.car_windows, a.rounds, a.wall_pairs) < 1:
        ap.error("--cars, --car-windows, --rounds and --wall-pairs must be at least 1")
    if a.json and not os.access(os.path.dirname(os.path.abspath(a.json)), os.W_OK):
        ap.error(f"--json: cannot write into the directory of {a.json}")   # said before the run, not after it
    os.environ["ROS_DOMAIN_ID"] = str(a.domain)
    import torch
    torch.set_num_threads(1)
    from yaw_retuner.core.blas import one_blas_thread
    one_blas_thread()                      # as every process of the project does
    from yaw_retuner.core.e3 import E3Spec, generate_e3
    from yaw_retuner.core.scenario import CAR, PAPER_TWIN
    from yaw_retuner.identification.graybox import car_graybox_fit
    from yaw_retuner.identification.intervals import calibrations_for
    from yaw_retuner.learning.predictor import Predictor
    from yaw_retuner.resources import shipped_model
    from yaw_retuner.retuner import TunerSettings, WindowTuner
    from yaw_retuner.retuner.tuner import network_estimate

    t_start = time.perf_counter()
    out = {"date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
           "python": platform.python_version()}
    # Each loop beside its own ping-pong, in rounds: the ratio of each pair, then the median over the rounds.
    sim, samples = a.sim_seconds, int(a.sim_seconds / 0.02)
    configs = [(f"{sc.name}, {'with' if t else 'without'} tuner", lambda sc=sc, t=t: lockstep(sc, sim, t))
               for sc in (PAPER_TWIN, CAR) for t in (False, True)]
    configs += [(f"{what}, {'with' if t else 'without'} tuner",
                 lambda t=t, f=f: (lambda steps: (steps, samples / steps))(message_pattern(samples, t, f)))
                for what, f in (("car's messages alone", False), ("fewest messages", True)) for t in (False, True)]
    rounds = []
    for _ in range(a.rounds):
        row = {}
        for name, run in configs:
            rate = ping_pong(a.seconds)
            steps, wall = run()
            row[name] = {"ping_pong": rate, "steps_per_s": steps, "wall_s": wall, "ratio_to_ping_pong": steps / rate}
        rounds.append(row)

    def median_of(name, key):
        return float(np.median([r[name][key] for r in rounds]))

    loops = {name: {k: median_of(name, k) for k in ("ping_pong", "steps_per_s", "wall_s", "ratio_to_ping_pong")}
             | {"ratio_range": [min(r[name]["ratio_to_ping_pong"] for r in rounds),
                                max(r[name]["ratio_to_ping_pong"] for r in rounds)]}
             for name, _ in configs}
    for t in ("without", "with"):
        loops[f"car, {t} tuner"]["graph_over_messages_alone"] = float(np.median(
            [r[f"car, {t} tuner"]["steps_per_s"] / r[f"car's messages alone, {t} tuner"]["steps_per_s"]
             for r in rounds]))
    out["ping_pong_round_trips_per_s"] = rate = float(np.median([r[n]["ping_pong"] for r in rounds for n in r]))
    out["lockstep"] = loops
    out["car_wall_over_twin_wall_with_tuner"] = float(np.median(
        [r["car, with tuner"]["wall_s"] / r["paper, with tuner"]["wall_s"] for r in rounds]))
    # The wall times side by side: the twin's and the car's graphs with the tuner run one right after the other,
    # in turn first (this machine's speed drifts within seconds), the median of the pairs' ratios.
    pairs = []
    for i in range(a.wall_pairs):
        order = (PAPER_TWIN, CAR) if i % 2 == 0 else (CAR, PAPER_TWIN)
        walls = {sc.name: lockstep(sc, sim, True)[1] for sc in order}
        pairs.append(walls["car"] / walls["paper"])
    out["car_over_twin_wall_pairs"] = {"median": float(np.median(pairs)), "pairs": pairs}
    # The target's budget, in the round trips of the ping-pong beside the fewest messages with the tuner (medians
    # over the rounds): at 0.6x a sample may take 1 / 0.6 round trips, the fewest messages take 1 / r of them (r
    # their ratio), and what is left must hold every computation.
    fewest = "fewest messages, with tuner"
    trip_us = 1e6 / float(np.median([r[fewest]["ping_pong"] for r in rounds]))
    r_fewest = loops[fewest]["ratio_to_ping_pong"]
    budget = {"target_ratio": 0.6, "round_trip_us": trip_us, "sample_budget_us": trip_us / 0.6,
              "fewest_messages_us": trip_us / r_fewest, "left_us": trip_us / 0.6 - trip_us / r_fewest}
    out["rounds"] = rounds

    w = generate_e3(a.windows, seed=17, spec=E3Spec(actuator_lag_range=(0.02, 0.02), sensor_delays=(1,)))
    u, y, v = w["u"], w["y"], w["speed"]
    e1 = Predictor(shipped_model("e1_wavenet.pt"), threads=1)
    e3 = Predictor(shipped_model("e3_wavenet.pt"), threads=1)
    e3_torch = Predictor(shipped_model("e3_wavenet.pt"), threads=1, optimise=False)

    def windows_in_turn(predict):
        """One call per window, the next window each time."""
        turn = iter(range(10 ** 9))
        return lambda: (lambda i: predict(u[i], y[i], i))(next(turn) % a.windows)

    def tuner_call(p):                                          # as the tuner's judge calls it (network_estimate)
        return windows_in_turn(lambda u_, y_, i: network_estimate(p, u_, y_, float(v[i]), start_only=True))

    net = interleaved_p50_ms({
        "e1_fast_ms": windows_in_turn(lambda u_, y_, i: e1.predict(u_, y_)), "e3_fast_ms": tuner_call(e3),
        "e3_torch_ms": tuner_call(e3_torch), "e3_matmul_floor_ms": matmul_floor(e3._numpy),
        "e3_alone_mirror_fast_ms": windows_in_turn(lambda u_, y_, i: e3.predict(u_, y_, speed=v[i])),
        "e3_alone_mirror_floor_ms": matmul_floor(e3._numpy, batch=2)}, 200)
    net["e3_fast_over_e1_fast"] = net["e3_fast_ms"] / net["e1_fast_ms"]
    net["e3_fast_over_floor"] = net["e3_fast_ms"] / net["e3_matmul_floor_ms"]
    net["e3_torch_over_fast"] = net["e3_torch_ms"] / net["e3_fast_ms"]
    net["e3_alone_mirror_over_its_floor"] = net["e3_alone_mirror_fast_ms"] / net["e3_alone_mirror_floor_ms"]
    out["network"] = net
    budget.update(sample_work_us(CAR, e3))
    work = budget["car_step_us"] + budget["pi_step_us"] + budget["tuner_buffer_us"]
    budget["work_us"] = work
    budget["work_over_left"] = work / budget["left_us"] if budget["left_us"] > 0 else None
    budget["fewest_with_work_ratio"] = trip_us / (budget["fewest_messages_us"] + work)   # the ratio they would reach
    out["lockstep_budget"] = budget

    cals, _ = calibrations_for(str(shipped_model("e3_wavenet.pt")), "", ("known", "estimated"))

    def told(**kw):
        return WindowTuner(e3, TunerSettings(apply_mode="log_only", actuator_lag=0.02, sensor_delay=1, **kw), cals)

    tuner = told()                               # a fresh tuner: its tyres not yet named, both models fitted
    named = {t: told(tyres=t) for t in ("linear", "pacejka")}   # once named: each window's own tyre model
    n = u.shape[1]
    stamps = np.arange(n, dtype=np.int64) * 20_000_000
    decide, unnamed, fits = [], [], []
    for i in range(a.windows):                   # window by window, the gray-box beside the decision
        judge = named["pacejka" if w["pacejka"][i] else "linear"].judge
        calls = {"named": lambda: judge(stamps, u[i], y[i], np.full(n, v[i])),
                 "unnamed": lambda: tuner.judge(stamps, u[i], y[i], np.full(n, v[i]))}
        if i < a.graybox_windows:
            calls["graybox"] = lambda: car_graybox_fit(u[i], y[i], float(v[i]))
        t = interleaved_p50_ms(calls, 3 if i < a.graybox_windows else 5)
        decide.append(t["named"])
        unnamed.append(t["unnamed"])
        if "graybox" in t:
            fits.append(t["graybox"])
    same = slice(0, len(fits))                    # the gray-box's windows
    out["decision"] = {"judge_ms_p50": float(np.median(decide[same])), "graybox_ms_p50": float(np.median(fits)),
                       "graybox_over_judge": float(np.median(fits) / np.median(decide[same])),
                       "judge_tyres_unnamed_ms_p50": float(np.median(unnamed[same])),
                       "graybox_over_judge_tyres_unnamed": float(np.median(fits) / np.median(unnamed[same])),
                       "judge_ms_p50_all_windows": float(np.median(decide)), "windows": a.windows,
                       "graybox_windows": len(fits), "parts": decision_parts(e3, u, y, v, a.windows),
                       "steady": steady_decisions(e3, cals, a.cars, a.car_windows)}
    out["seconds"] = time.perf_counter() - t_start

    print(f"{out['date']}, {out['machine']}; one run, {out['seconds']:.0f} s")
    print(f"ping-pong: {rate:,.0f} round trips/s, median of the {a.rounds} x {len(configs)} beside the loops")
    for name, r in loops.items():
        lo, hi = r["ratio_range"]
        close = f"; the graph {r['graph_over_messages_alone']:.2f} of its messages alone" \
            if "graph_over_messages_alone" in r else ""
        print(f"lock-step {name}: {r['steps_per_s']:,.0f} steps/s = {r['ratio_to_ping_pong']:.2f}x the ping-pong "
              f"beside it ({lo:.2f}-{hi:.2f} over {a.rounds} rounds){close}")
    w = out["car_over_twin_wall_pairs"]
    print(f"the car's graph with the tuner: {w['median']:.2f}x the twin's wall time (median of {a.wall_pairs} pairs "
          f"run one after the other, {min(w['pairs']):.2f}-{max(w['pairs']):.2f}; over the rounds above "
          f"{out['car_wall_over_twin_wall_with_tuner']:.2f}x)")
    b = out["lockstep_budget"]
    print(f"lock-step at 0.6x the ping-pong ({b['round_trip_us']:.0f} us a round trip): {b['sample_budget_us']:.0f} "
          f"us a sample; the fewest messages with the "
          f"tuner take {b['fewest_messages_us']:.0f} us, leaving {b['left_us']:.0f} us for all computation; the work "
          f"no loop does without takes {b['work_us']:.0f} us (the car's step {b['car_step_us']:.1f}, the PI's "
          f"{b['pi_step_us']:.1f}, the tuner's buffering {b['tuner_buffer_us']:.1f} us): the fewest messages with it "
          f"{b['fewest_with_work_ratio']:.2f}x the ping-pong")
    print(f"network, one window p50: E1 fast {net['e1_fast_ms']:.3f} ms (reference); E3 fast {net['e3_fast_ms']:.3f} "
          f"ms = {net['e3_fast_over_e1_fast']:.2f}x E1, {net['e3_fast_over_floor']:.2f}x its matmul floor "
          f"({net['e3_matmul_floor_ms']:.3f} ms); E3 PyTorch {net['e3_torch_ms']:.3f} ms = "
          f"{net['e3_torch_over_fast']:.2f}x its fast path; E3 alone with its mirror image "
          f"{net['e3_alone_mirror_fast_ms']:.3f} ms = {net['e3_alone_mirror_over_its_floor']:.2f}x its floor")
    d = out["decision"]
    print(f"E3 decision p50 {d['judge_ms_p50']:.1f} ms (the tyres named; {d['judge_tyres_unnamed_ms_p50']:.1f} ms "
          f"before: both fitted); extended gray-box p50 {d['graybox_ms_p50']:.0f} ms = {d['graybox_over_judge']:.0f}x "
          f"the decision ({d['graybox_over_judge_tyres_unnamed']:.0f}x before the tyres are named), on the same "
          f"{d['graybox_windows']} windows, taken in turn (the decision on all {d['windows']}: "
          f"{d['judge_ms_p50_all_windows']:.1f} ms)")
    st = d["steady"]

    def ms(x):
        return "-" if x is None else f"{x:.2f}"
    print(f"E3 decision in steady driving (the node's path, {st['cars']} cars x {a.car_windows} windows, "
          f"{100 * st['warm_share']:.0f} % of them warm): p50 {st['decision_ms_p50']:.2f} ms (warm "
          f"{ms(st['warm_ms_p50'])}, full {ms(st['full_ms_p50'])}); the gray-box on the same windows in turn p50 "
          f"{st['graybox_ms_p50']:.0f} ms = {st['graybox_over_decision']:.0f}x the decision; kp {st['kp_rms_pct']:.2f} "
          f"%, Ti {st['ti_rms_pct']:.2f} % rms against R of the true cars ({100 * st['accepted_share']:.0f} % "
          "accepted)")
    f = st["every_window_in_full"]
    print(f"the same tuner deciding every window in full (warm_windows 0) on the same windows: p50 "
          f"{f['decision_ms_p50']:.2f} ms; kp {f['kp_rms_pct']:.2f} %, Ti {f['ti_rms_pct']:.2f} % rms "
          f"({100 * f['accepted_share']:.0f} % accepted)")
    sim = d["parts"]["one_simulation_ms"]
    names = ", ".join(f"{k[:-3].replace('_', ' ')} {t:.2f} ms" for k, t in d["parts"].items())
    print(f"the decision's parts, p50: {names}"
          f"; in simulations of the car over a window: the decision {d['judge_ms_p50'] / sim:.0f}, the gray-box "
          f"{d['graybox_ms_p50'] / sim:.0f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
