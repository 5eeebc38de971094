"""`csm_record`: record the node's stream to a rosbag2 on the pip path (no rosbag2 wheels exist),
with the pure-Python `rosbags` library::

    csm_record -o run1 --duration 10
    csm_record -o lab --topics points /clock --ros-args -r __ns:=/lab

The bag is what ``ros2 bag record`` writes on Jazzy: metadata version 9, storage ``mcap``
(Jazzy's default) or ``sqlite3``, CDR serialization, each topic with its Jazzy message
definition and RIHS01 type hash (`rosbags`' ``ROS2_JAZZY`` type store) and the QoS its
publishers offer, so ``ros2 bag play`` on a full Jazzy install replays it. Messages are
stored as received (raw CDR: nothing is deserialised or re-serialised), stamped with the
receive time of this node's clock (sim time with ``-p use_sim_time:=true``).

Topics (default: ``points``, ``fracture_events``, ``fracture_markers``, ``/clock``,
``/diagnostics``) are relative names, so namespacing and remapping work; one without a
publisher yet is subscribed as soon as it appears. Recording stops `--duration` seconds of wall
time after the first subscription matched a publisher (so the bag spans the duration asked
for; 0: on Ctrl-C or SIGTERM; with no publisher within `MATCH_TIMEOUT` it stops with a
warning); the bag is closed cleanly either way, its metadata naming the ROS distribution
(``$ROS_DISTRO``, else ``jazzy``: the library writing it would say ``rosbags``).
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Iterable, Sequence

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from csm_ros.ros.discovery import VARIABLE, keep_discovery_local

NODE_NAME = "csm_record"
#: What the node publishes (relative names resolve under the recorder's namespace).
DEFAULT_TOPICS = ("points", "fracture_events", "fracture_markers", "/clock", "/diagnostics")
#: Storage plugins (`--storage`); mcap is Jazzy's default.
STORAGES = ("mcap", "sqlite3")
#: rosbag2 metadata version Jazzy writes (Jazzy reads 8 and 9).
BAG_VERSION = 9
#: Subscription queue depth of every recorded topic.
DEPTH = 100
#: How often topics without a publisher are looked for [s].
DISCOVERY_PERIOD = 0.2
#: With `--duration`, the longest wait for a first publisher [s] before giving up.
MATCH_TIMEOUT = 30.0


def ros_distro() -> str:
    """The ROS distribution the bag is written for: ``$ROS_DISTRO``, else ``jazzy`` (the
    type store and the pip wheels are Jazzy's)."""
    import os
    return os.environ.get("ROS_DISTRO") or "jazzy"


def default_output(now: datetime | None = None) -> str:
    """``csm_YYYY_MM_DD-HH_MM_SS`` (like ros2 bag's default name), in the current directory."""
    return (now or datetime.now()).strftime("csm_%Y_%m_%d-%H_%M_%S")


def type_hash_string(type_hash) -> str:
    """``RIHS01_<hex>`` of an rclpy TypeHash (as in a bag's type_description_hash); '' if unset."""
    value = bytes(getattr(type_hash, "value", b"") or b"")
    if getattr(type_hash, "version", 0) != 1 or not any(value):
        return ""
    return "RIHS01_" + value.hex()


def _qos_time(d: Duration):
    from rosbags.interfaces import QosTime
    ns = int(d.nanoseconds)
    return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def to_bag_qos(profile: QoSProfile):
    """The rosbags `Qos` of an rclpy QoS profile (enum values are rmw's on both sides)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """A QoS that receives from every publisher in `offered` (as ros2 bag record adapts it):
    reliable / transient-local only when all publishers offer it, keep last `DEPTH`."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def message_class(msgtype: str):
    """The Python class of a ROS type name such as ``sensor_msgs/msg/PointCloud2``."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class BagWriter:
    """A rosbag2 being written (rosbags `Writer`, Jazzy type store, CDR).

    Args:
        path: bag directory to create (must not exist).
        storage: ``mcap`` or ``sqlite3``.
    """

    def __init__(self, path: str | Path, storage: str = "mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
        if storage not in STORAGES:
            raise ValueError(f"unknown storage '{storage}' (use {', '.join(STORAGES)})")
        self.path, self.storage = Path(path), storage
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(Path(path), version=BAG_VERSION,
                              storage_plugin=StoragePlugin[storage.upper()])
        # a non-empty map: rosbag2 reads custom_data (metadata version >= 6) as a string map
        self._writer.set_custom_data("recorded_by", NODE_NAME)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, offered: Iterable = ()) -> str:
        """Register `topic` of ROS type `msgtype` with the publishers' QoS (rosbags `Qos`).
        Returns the RIHS01 type hash written (the Jazzy definition's); raises ValueError for
        a type the Jazzy type store does not know."""
        if msgtype not in self.typestore.fielddefs:
            raise ValueError(f"type {msgtype} is not in the ROS 2 Jazzy type store")
        conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                           serialization_format="cdr", offered_qos_profiles=list(offered))
        self._connections[topic] = conn
        self.counts[topic] = 0
        return conn.digest

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Store one serialized (CDR, with its encapsulation header) message at `stamp_ns` [ns]."""
        self._writer.write(self._connections[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Write the metadata and close the storage (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            self._write_distro(ros_distro())

    def _write_distro(self, distro: str) -> None:
        """Name `distro` in metadata.yaml (and, for sqlite3, in the database's schema and
        metadata tables) where the library wrote its own name."""
        import sqlite3

        import yaml
        meta = self.path / "metadata.yaml"
        doc = yaml.safe_load(meta.read_text(encoding="utf-8"))
        doc["rosbag2_bagfile_information"]["ros_distro"] = distro
        meta.write_text(yaml.safe_dump(doc, default_flow_style=False), encoding="utf-8")
        if self.storage == "sqlite3":
            for db in self.path.glob("*.db3"):
                with sqlite3.connect(db) as conn:
                    conn.execute("UPDATE schema SET ros_distro = ?", (distro,))
                    conn.execute("UPDATE metadata SET metadata = replace(metadata, 'ros_distro: rosbags', ?)",
                                 (f"ros_distro: {distro}",))


class Recorder(Node):
    """Subscribes raw to `topics` as their publishers appear and writes to `bag`."""

    def __init__(self, bag: BagWriter, topics: Sequence[str], **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.bag = bag
        self.waiting = {self.resolve_topic_name(t) for t in topics}
        self.recording: dict[str, str] = {}  # resolved topic -> type
        self._subs = []
        self.create_timer(DISCOVERY_PERIOD, self._discover)
        self._discover()

    def _discover(self) -> None:
        if not self.waiting:
            return
        types = dict(self.get_topic_names_and_types())
        for topic in sorted(self.waiting & set(types)):
            self.waiting.discard(topic)
            self._start(topic, types[topic])

    def _start(self, topic: str, msgtypes: list[str]) -> None:
        if len(msgtypes) != 1:
            self.get_logger().error(f"not recording {topic}: it has several types ({', '.join(msgtypes)})")
            return
        msgtype = msgtypes[0]
        infos = self.get_publishers_info_by_topic(topic)
        offered = [i.qos_profile for i in infos]
        try:
            cls = message_class(msgtype)
            digest = self.bag.add_topic(topic, msgtype, [to_bag_qos(q) for q in offered])
        except (ValueError, ImportError, AttributeError) as e:
            self.get_logger().error(f"not recording {topic}: {e}")
            return
        graph = {type_hash_string(i.topic_type_hash) for i in infos} - {""}
        if graph and graph != {digest}:
            self.get_logger().warning(f"{topic}: publishers' type hash {', '.join(sorted(graph))} differs from "
                                      f"the Jazzy definition's {digest} (not a Jazzy publisher?)")
        self._subs.append(self.create_subscription(
            cls, topic, lambda data, t=topic: self._on_message(t, data), subscription_qos(offered), raw=True))
        self._subs[-1].csm_topic = topic
        self.recording[topic] = msgtype
        self.get_logger().info(f"recording {topic} ({msgtype})")

    def _on_message(self, topic: str, data: bytes) -> None:
        self.bag.write(topic, self.get_clock().now().nanoseconds, data)

    def matched(self) -> bool:
        """Whether some recorded subscription has matched a publisher."""
        return any(sub.get_publisher_count() > 0 for sub in self._subs)


def _parse(argv):
    ap = argparse.ArgumentParser(prog="csm_record", description="Record the csm_node stream to a rosbag2 "
                                 "(Jazzy format, mcap or sqlite3) with the rosbags library.")
    ap.add_argument("-o", "--output", default=None,
                    help="bag directory to create (default csm_YYYY_MM_DD-HH_MM_SS; must not exist)")
    ap.add_argument("--topics", nargs="+", default=list(DEFAULT_TOPICS),
                    help=f"topics to record (default: {' '.join(DEFAULT_TOPICS)})")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many seconds of wall time (default 0: until Ctrl-C)")
    ap.add_argument("--storage", choices=STORAGES, default="mcap", help="storage plugin (default mcap)")
    opts = ap.parse_args(argv)
    if not opts.duration >= 0.0:
        ap.error("--duration must be >= 0")
    return opts


def main(args=None) -> None:
    """Console entry point `csm_record` (exit status 0 once the bag is closed)."""
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else list(args)
    opts = _parse(remove_ros_args(argv)[1:])
    output = Path(opts.output or default_output())
    if output.exists():
        sys.exit(f"csm_record: {output} exists already; give another --output")
    replaced = keep_discovery_local()
    # SIGTERM ends the loop at a spin boundary (rclpy's own handler would shut the context down
    # under a running spin_once, which then fails to build its wait set); Ctrl-C raises
    # KeyboardInterrupt as usual
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    bag = BagWriter(output, opts.storage)
    node = None
    code = 0
    try:
        node = Recorder(bag, opts.topics)
        log = node.get_logger()
        if replaced:
            log.info(f"{VARIABLE} was '{replaced}'; the recorder keeps discovery on LOCALHOST")
        log.info(f"writing {output} ({opts.storage})" + (f" for {opts.duration:g} s" if opts.duration else ""))
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        end = None  # with --duration: duration seconds after the first subscription matched
        give_up = time.monotonic() + max(MATCH_TIMEOUT, opts.duration)
        while rclpy.ok() and not stop.is_set() and (end is None or time.monotonic() < end):
            if opts.duration and end is None:
                if node.matched():
                    end = time.monotonic() + opts.duration
                    log.info(f"subscriptions matched: recording for {opts.duration:g} s")
                elif time.monotonic() > give_up:
                    log.warning(f"no publisher of {', '.join(opts.topics)} within "
                                f"{max(MATCH_TIMEOUT, opts.duration):.0f} s; stopping")
                    break
            executor.spin_once(timeout_sec=0.05 if end is None else max(0.0, min(0.05, end - time.monotonic())))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:  # noqa: BLE001 - report, close the bag, exit 1
        rclpy.logging.get_logger(NODE_NAME).fatal(f"{type(e).__name__}: {e}")
        code = 1
    finally:
        bag.close()
        counts = ", ".join(f"{t}: {n}" for t, n in bag.counts.items()) or "no topics"
        rclpy.logging.get_logger(NODE_NAME).info(f"closed {output} ({counts})")
        if node is not None:
            missing = sorted(node.waiting)
            if missing:
                rclpy.logging.get_logger(NODE_NAME).warning(f"never published: {', '.join(missing)}")
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        sys.exit(code)


if __name__ == "__main__":
    main()
