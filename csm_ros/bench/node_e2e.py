"""The real `csm_node` end to end, and what publishing one point cloud costs.

`run_node` starts ``python -m csm_ros.ros.node`` as a subprocess in a private namespace (its
``/clock`` and ``/diagnostics`` remapped into it too, so other nodes on the same domain never
mix in), subscribes to ``points``, ``clock`` and ``diagnostics`` from this process, and
reports:

- received cloud rate against the step rate (``/clock`` is published every step; the node's
  own ``steps_per_second`` from its diagnostics is reported beside it);
- latency from the clock to receipt: the node publishes ``/clock`` of a step's end time just
  before it runs the step, and the cloud of the same step after it, staged and packed, both
  stamped with that time; the middleware's receipt time of the cloud minus the clock message's
  source (write) time of the same stamp is step + staging + packing + publish + transport
  (system clock, same machine; taken from rclpy's message info, so executor delays in this
  process do not count; the key keeps its name ``latency_step_end_to_receipt``);
- latency from publish to receipt: the cloud's receipt minus its own source timestamp;
- at a real-time factor: how late each cloud arrives against its stamp, relative to the
  earliest one, and how many arrive more than one frame (the step period) late;
- serialization cost: `rclpy.serialization.serialize_message` / `deserialize_message` of a
  received cloud.

This is the only bench module that imports ROS (lazily, inside functions), so the rest of
``csm_bench`` runs without a ROS installation.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import deque

from .provenance import REPO_ROOT
from .timing import summarize


def ensure_ros_env() -> dict:
    """Keep DDS discovery on this machine: set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
    ROS_DOMAIN_ID (a random private one when unset) in this process's environment."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    return {k: os.environ[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")}


# -- the cost of one cloud ------------------------------------------------------------------------
def publish_path_cost(sim, repeats: int) -> dict:
    """Time the node's per-cloud path on `sim` without a ROS graph: staging (the cloud packed on
    the device and copied to the host, `csm_ros.ros.staging.CloudStaging`), the message around
    its bytes (`packed_points_to_cloud`, one message filled again, as the node does) and serialization; and, as ``fields``, the per-field
    path the node used before (`PointStaging`: four copies, then `points_to_cloud`). Returns
    per-call summaries [ms] and the message size [bytes]."""
    import numpy as np
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from csm_ros.ros.pointcloud import FRAGMENT_PALETTE, POINT_DTYPE, packed_points_to_cloud, points_to_cloud
    from csm_ros.ros.staging import CloudStaging, PointStaging

    from .timing import synchronize

    staging, fields_staging = CloudStaging(FRAGMENT_PALETTE), PointStaging()
    buffer = np.empty(sim.particle_count, POINT_DTYPE)
    header = Header(frame_id="world")
    stage_ms, pack_ms, ser_ms, de_ms, fields_ms = [], [], [], [], []
    msg = data = None
    for _ in range(int(repeats)):
        synchronize(sim.device)
        t0 = time.perf_counter()
        staging.begin(sim)
        packed = staging.finish()
        t1 = time.perf_counter()
        msg = packed_points_to_cloud(header, packed, len(packed) // POINT_DTYPE.itemsize, out=msg)
        t2 = time.perf_counter()
        data = serialize_message(msg)
        t3 = time.perf_counter()
        deserialize_message(data, PointCloud2)
        t4 = time.perf_counter()
        synchronize(sim.device)
        t5 = time.perf_counter()
        fields_staging.begin(sim)
        host = fields_staging.finish()
        points_to_cloud(header, host["positions"], host["fragment"], host["cluster"], host["strain"], out=buffer)
        fields_ms.append(1e3 * (time.perf_counter() - t5))
        stage_ms.append(1e3 * (t1 - t0))
        pack_ms.append(1e3 * (t2 - t1))
        ser_ms.append(1e3 * (t3 - t2))
        de_ms.append(1e3 * (t4 - t3))
    total = [a + b for a, b in zip(stage_ms, pack_ms)]
    return {"points": int(msg.width) if msg is not None else 0, "bytes": len(data) if data is not None else 0,
            "staging": summarize(stage_ms), "packing": summarize(pack_ms), "staging_and_packing": summarize(total),
            "serialize": summarize(ser_ms), "deserialize": summarize(de_ms),
            "fields_staging_and_packing": summarize(fields_ms)}


def serialization_cost(msg, repeats: int) -> dict:
    from rclpy.serialization import deserialize_message, serialize_message

    ser, de, data = [], [], b""
    for _ in range(int(repeats)):
        t = time.perf_counter()
        data = serialize_message(msg)
        t1 = time.perf_counter()
        deserialize_message(data, type(msg))
        de.append(1e3 * (time.perf_counter() - t1))
        ser.append(1e3 * (t1 - t))
    return {"bytes": len(data), "serialize": summarize(ser), "deserialize": summarize(de)}


# -- the node in a subprocess ---------------------------------------------------------------------
class NodeProcess:
    """``python -m csm_ros.ros.node`` in its own session; output kept (last lines) in the background."""

    def __init__(self, ros_args: list[str]):
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
        self.command = [sys.executable, "-m", "csm_ros.ros.node", "--ros-args", *ros_args]
        self.proc = subprocess.Popen(self.command, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.pid = self.proc.pid
        self.lines: deque[str] = deque(maxlen=200)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> dict:
        """SIGTERM, wait up to `timeout` [s], then SIGKILL this PID only. Returns how it ended."""
        killed = False
        if self.proc.poll() is None:
            try:
                os.kill(self.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                killed = True
                os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(10)
        self._reader.join(5)
        return {"returncode": self.proc.returncode, "killed": killed}


class _Recorder:
    """What arrived from the node, filled by rclpy callbacks that take the message info, whose
    ``source_timestamp`` (publisher's write) and ``received_timestamp`` (this process's
    middleware receipt) [ns, system clock] are free of executor scheduling delays."""

    def __init__(self):
        self.lock = threading.Lock()
        self.recording = False
        self.points: list[tuple[int, int, int, int]] = []  # (stamp, source, received [ns], width)
        self.clock: dict[int, int] = {}                      # stamp [ns] -> source timestamp [ns]
        self.diagnostics: list[dict] = []
        self.first_points = threading.Event()
        self.last_cloud = None
        self.fallback_times = 0  # messages whose info lacked middleware timestamps

    @staticmethod
    def _ns(stamp) -> int:
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

    def _times(self, info) -> tuple[int, int]:
        now = time.time_ns()
        src = int(info.get("source_timestamp", 0) or 0) if isinstance(info, dict) else 0
        rcv = int(info.get("received_timestamp", 0) or 0) if isinstance(info, dict) else 0
        if not (src and rcv):
            self.fallback_times += 1  # the callback time stands in (includes executor delay)
        return (src or now), (rcv or now)

    def on_points(self, msg, info) -> None:
        src, rcv = self._times(info)
        self.first_points.set()
        with self.lock:
            self.last_cloud = msg
            if self.recording:
                self.points.append((self._ns(msg.header.stamp), src, rcv, int(msg.width)))

    def on_clock(self, msg, info) -> None:
        src, _ = self._times(info)
        with self.lock:
            if self.recording:
                self.clock[self._ns(msg.clock)] = src

    def on_diagnostics(self, msg) -> None:
        with self.lock:
            if self.recording:
                for st in msg.status:
                    self.diagnostics.append({kv.key: kv.value for kv in st.values})


def _median_value(diags: list[dict], key: str) -> float:
    vals = []
    for d in diags:
        try:
            vals.append(float(d[key]))
        except (KeyError, ValueError):
            pass
    return summarize(vals)["median_ms"] if vals else float("nan")


def run_node(scene: str, *, seconds: float, device: str = "cpu", realtime_factor: float = 1.0,
             startup_timeout: float = 120.0, serialize_repeats: int = 50) -> dict:
    """Run the node on `scene` with one subscriber for `seconds` [s] of wall time after the first
    cloud arrived; see the module docstring for what is measured."""
    ros_env = ensure_ros_env()
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    ns = f"/csm_bench_{os.getpid()}"
    node_args = ["-r", f"__ns:={ns}", "-r", f"/clock:={ns}/clock", "-r", f"/diagnostics:={ns}/diagnostics",
                 "-p", f"scene:={scene}", "-p", f"solver.device:={device}",
                 "-p", f"solver.realtime_factor:={float(realtime_factor)}"]
    rec = _Recorder()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("csm_bench_subscriber", context=ctx)
    reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(PointCloud2, f"{ns}/points", rec.on_points, reliable)
    node.create_subscription(Clock, f"{ns}/clock", rec.on_clock,
                             QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                                        reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, f"{ns}/diagnostics", rec.on_diagnostics, reliable)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    spinner = threading.Thread(target=_spin, args=(executor,), daemon=True)
    spinner.start()
    proc = NodeProcess(node_args)
    result = {"scene": scene, "device": device, "realtime_factor": float(realtime_factor),
              "namespace": ns, "ros_env": ros_env, "node_command": "python -m csm_ros.ros.node --ros-args "
              + " ".join(node_args)}
    try:
        t_start = time.perf_counter()
        while not rec.first_points.wait(0.2):
            if not proc.running() or time.perf_counter() - t_start > startup_timeout:
                raise RuntimeError("the node published no cloud ("
                                   + ("exited" if not proc.running() else f"timeout {startup_timeout:.0f} s")
                                   + "); its last output:\n" + "\n".join(list(proc.lines)[-20:]))
        result["startup_s"] = time.perf_counter() - t_start
        with rec.lock:
            rec.recording = True
        t0 = time.perf_counter()
        time.sleep(float(seconds))
        with rec.lock:
            rec.recording = False
            window = time.perf_counter() - t0
            points, clock, diags, cloud = list(rec.points), dict(rec.clock), list(rec.diagnostics), rec.last_cloud
    finally:
        result["shutdown"] = proc.stop()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        spinner.join(5)
    result.update(_analyse(points, clock, diags, window, realtime_factor))
    result["messages_without_middleware_timestamps"] = rec.fallback_times
    if cloud is not None:
        result["serialization"] = serialization_cost(cloud, serialize_repeats)
    result["node_output_tail"] = list(proc.lines)[-5:]
    return result


def _spin(executor) -> None:
    try:
        executor.spin()
    except Exception:  # noqa: BLE001 - the context was shut down under it
        pass


def _analyse(points, clock, diags, window: float, rtf: float) -> dict:
    step_end = [1e-6 * (rcv - clock[st]) for st, _src, rcv, _ in points if st in clock]
    transport = [1e-6 * (rcv - src) for _st, src, rcv, _ in points]
    out = {
        "window_s": window,
        "clouds_received": len(points),
        "received_per_second": len(points) / window,
        "steps_seen_on_clock": len(clock),
        "steps_per_second_clock": len(clock) / window,
        "steps_per_second_diagnostics": _median_value(diags, "steps_per_second"),
        "node_step_ms_mean": _median_value(diags, "step_ms_mean"),
        "node_publish_ms_mean": _median_value(diags, "publish_ms_mean"),
        "diagnostics_received": len(diags),
        "points_per_cloud": points[-1][3] if points else 0,
        "latency_step_end_to_receipt": summarize(step_end),
        "latency_matched": len(step_end),
        "latency_publish_to_receipt": summarize(transport),
    }
    steps = out["steps_per_second_clock"]
    out["received_over_steps"] = out["received_per_second"] / steps if steps else float("nan")
    if rtf > 0 and points:
        delay = [1e-9 * rcv - st * 1e-9 / rtf for st, _src, rcv, _ in points]
        base = min(delay)
        spread = [1e3 * (d - base) for d in delay]
        out["stamp_to_receipt_spread"] = summarize(spread)
        stamps = sorted(clock)
        if len(stamps) > 2:
            frame_ms = 1e-6 * float(sorted(b - a for a, b in zip(stamps, stamps[1:]))[len(stamps) // 2]) / rtf
            out["frame_ms"] = frame_ms
            out["clouds_late_over_one_frame"] = sum(1 for x in spread if x > frame_ms)
    return out


def node_text(r: dict) -> str:
    from .report import table

    lat = r["latency_step_end_to_receipt"]
    rows = [["clouds received / s", r["received_per_second"]],
            ["steps / s (clock topic)", r["steps_per_second_clock"]],
            ["steps / s (node diagnostics)", r["steps_per_second_diagnostics"]],
            ["received / steps", r["received_over_steps"]],
            ["points per cloud", r["points_per_cloud"]],
            ["node step ms (diagnostics mean)", r["node_step_ms_mean"]],
            ["node publish ms (staging+pack+publish, mean)", r["node_publish_ms_mean"]],
            ["latency step end -> receipt ms, median", lat["median_ms"]],
            ["  p5 / p95", f"{lat['p5_ms']:.3f} / {lat['p95_ms']:.3f}"],
            ["  clouds matched to a step", r["latency_matched"]],
            ["latency publish -> receipt ms, median / p95",
             f"{r['latency_publish_to_receipt']['median_ms']:.3f} / {r['latency_publish_to_receipt']['p95_ms']:.3f}"]]
    if "stamp_to_receipt_spread" in r:
        sp = r["stamp_to_receipt_spread"]
        rows.append(["stamp -> receipt spread over the fastest ms, median / p99 / max",
                     f"{sp['median_ms']:.3f} / {sp['p99_ms']:.3f} / {sp['max_ms']:.3f}"])
        if "frame_ms" in r:
            rows.append([f"clouds later than one frame ({r['frame_ms']:.2f} ms) behind the fastest",
                         r["clouds_late_over_one_frame"]])
    ser = r.get("serialization")
    if ser:
        rows += [["serialize ms per cloud, median", ser["serialize"]["median_ms"]],
                 ["deserialize ms per cloud, median", ser["deserialize"]["median_ms"]],
                 ["serialized bytes per cloud", ser["bytes"]]]
    rows += [["window s", r["window_s"]], ["node start-up s (to first cloud)", r.get("startup_s", float("nan"))],
             ["node exit", f"rc {r['shutdown']['returncode']}" + (" (killed)" if r["shutdown"]["killed"] else
                                                                  " after SIGTERM")]]
    return (f"scene {r['scene']} on {r['device']}, real-time factor {r['realtime_factor']:g}, namespace "
            f"{r['namespace']}\n" + table(["measure", "value"], rows))
