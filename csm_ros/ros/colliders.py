"""The node's side of the kinematic colliders (`csm_ros.solver.contact.colliders`).

For every collider of the running simulation (declared in the scene, in the ``colliders``
parameter, or on the ``interaction`` topic) the node has

* ``<collider>/pose`` (geometry_msgs/PoseStamped, subscribed): pose samples in the simulation
  frame (``output.frame_id``, the collider's ``parent_frame`` or an empty frame_id), stamped in
  simulation time (a zero stamp: reach the pose at the end of the next step). Samples that are
  not finite, in an unknown frame, older than the last accepted one or too far in the future
  are refused and counted (/diagnostics ``collider_poses_refused*``). Frames through TF are not
  supported (the pip path has no tf2_ros): such samples count as ``unknown_frame``.
* ``<collider>/grasp`` (std_msgs/Bool, subscribed): grasp on / off.
* ``<collider>/wrench`` (geometry_msgs/WrenchStamped, published every step): the net force [N]
  and torque [N m] (about the collider frame's origin) the body exerted on the collider over the
  step, in the collider's frame (``frame_id``: the collider's frame_id), stamped with the
  simulation time at the step's end.

Subscriptions and publishers are made and destroyed on the executor thread (a guard condition
the simulation thread triggers when the collider set changed), so entity changes never race
the executor's wait set.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from geometry_msgs.msg import Point, PoseStamped, Quaternion, WrenchStamped
from std_msgs.msg import Bool, ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.solver.contact.colliders import REFUSALS, Collider, PoseRefused
from csm_ros.spec.colliders import colliders_from_text  # noqa: F401 - the node's parameter

#: QoS depth of the pose and grasp subscriptions and the wrench publishers.
DEPTH = 10
#: Marker namespace of the colliders on ``fracture_markers`` (RViz and csm_view draw them).
NS_COLLIDERS = "colliders"
#: Shortest wall time between two collider marker updates [s].
MARKER_PERIOD = 0.1
#: Markers per collider (a capsule is a cylinder and two spheres).
MARKERS_PER_COLLIDER = 3


def collider_markers(header, index: int, item: Collider, position, orientation) -> list[Marker]:
    """RViz markers of one collider at a pose (ids index * MARKERS_PER_COLLIDER + 0..2; a
    grasping collider is drawn red, else green)."""
    rgba = (0.9, 0.3, 0.2, 0.7) if item.grasp else (0.3, 0.8, 0.4, 0.6)
    d = [float(v) for v in item.dimensions]
    q = Quaternion(x=float(orientation[0]), y=float(orientation[1]), z=float(orientation[2]), w=float(orientation[3]))
    parts = []  # (marker type, centre in the collider frame, scale)
    if item.shape == "mesh":  # drawn as its bounding box
        lo, hi = item.vertices.min(0), item.vertices.max(0)
        parts.append((Marker.CUBE, tuple(0.5 * (lo + hi)), list(hi - lo)))
    elif item.shape == "box":
        parts.append((Marker.CUBE, (0.0, 0.0, 0.0), d))
    elif item.shape == "sphere":
        parts.append((Marker.SPHERE, (0.0, 0.0, 0.0), [2.0 * d[0]] * 3))
    else:  # cylinder / capsule: [height, radius] along z
        parts.append((Marker.CYLINDER, (0.0, 0.0, 0.0), [2.0 * d[1], 2.0 * d[1], d[0]]))
        if item.shape == "capsule":
            parts += [(Marker.SPHERE, (0.0, 0.0, s * 0.5 * d[0]), [2.0 * d[1]] * 3) for s in (1.0, -1.0)]
    from csm_ros.solver.contact.colliders import rotate_inv

    out = []
    for j, (kind, centre, scale) in enumerate(parts):
        m = Marker(header=header, ns=NS_COLLIDERS, id=index * MARKERS_PER_COLLIDER + j, type=kind,
                   action=Marker.ADD)
        # centre in the world: the inverse of rotate_inv with the conjugate quaternion
        conj = np.array([-orientation[0], -orientation[1], -orientation[2], orientation[3]])
        c = np.asarray(position, np.float64) + rotate_inv(conj, np.asarray(centre, np.float64))
        m.pose.position = Point(x=float(c[0]), y=float(c[1]), z=float(c[2]))
        m.pose.orientation = q
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in scale)
        m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
        out.append(m)
    return out


def stamp_seconds(stamp) -> float | None:
    """A message stamp in seconds, None for a zero stamp."""
    if stamp.sec == 0 and stamp.nanosec == 0:
        return None
    return stamp.sec + 1e-9 * stamp.nanosec


class ColliderBridge:
    """Topics of the colliders of `node.sim` (module docstring)."""

    def __init__(self, node):
        self.node = node
        self._lock = threading.Lock()
        self._subs: dict[str, tuple] = {}
        self._pubs: dict[str, object] = {}
        self._names: tuple[str, ...] = ()
        self._version = None
        self.unknown = 0  # pose samples for colliders that do not exist (any more)
        self._refused_gone = {r: 0 for r in REFUSALS}  # counts of colliders since removed
        self._accepted_gone = 0
        self._seen: dict[str, Collider] = {}
        self._last: dict = {}  # the wrenches of the last step (simulation thread)
        self._marker_wall = 0.0
        self._marker_slots = 0  # marker ids in use (collider slots * MARKERS_PER_COLLIDER)
        self._guard = node.create_guard_condition(self._update_entities)

    # -- simulation thread ----------------------------------------------------------------------
    def colliders(self) -> dict[str, Collider]:
        return self.node.sim.control.of_type(Collider)

    def check(self) -> None:
        """Before a step: when the collider set changed, have the executor make the topics."""
        control = self.node.sim.control
        key = (id(control), control.version)
        if key == self._version:
            return
        self._version = key
        names = tuple(self.colliders())
        if names != self._names:
            self._names = names
            self._guard.trigger()

    def publish(self, sim) -> None:
        """After a step: one WrenchStamped per collider, and their markers (at most every
        `MARKER_PERIOD`, while fracture_markers has subscribers)."""
        self._publish_markers(sim)
        stage = sim.solver.collider_stage
        if stage is None or not stage.count:
            self._last = {}
            return
        wrenches = self._last = stage.wrenches()
        with self._lock:
            pubs = dict(self._pubs)
        t = self.node.stream.header(sim).stamp
        for name, w in wrenches.items():
            pub = pubs.get(name)
            item = sim.control.get(name)
            if pub is None or not isinstance(item, Collider):
                continue
            msg = WrenchStamped()
            msg.header.stamp = t
            msg.header.frame_id = item.frame_id or name
            f, m = w.force_local, w.torque_local
            msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(c) for c in f)
            msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = (float(c) for c in m)
            pub.publish(msg)

    def _publish_markers(self, sim) -> None:
        pub = self.node.stream.markers_pub
        now = time.monotonic()
        if pub.get_subscription_count() == 0 or now - self._marker_wall < MARKER_PERIOD:
            return
        self._marker_wall = now
        header = self.node.stream.header(sim)
        out = []
        items = self.colliders()
        for i, item in enumerate(items.values()):
            p, q = item.pose_at(sim.time)
            out += collider_markers(header, i, item, p, q)
        used = {m.id for m in out}
        out += [Marker(header=header, ns=NS_COLLIDERS, id=k, action=Marker.DELETE)
                for k in range(self._marker_slots) if k not in used]
        self._marker_slots = len(items) * MARKERS_PER_COLLIDER
        if out:
            pub.publish(MarkerArray(markers=out))

    # -- executor thread ------------------------------------------------------------------------
    def _update_entities(self) -> None:
        names = set(self._names)
        node = self.node
        with self._lock:
            for name in [n for n in self._subs if n not in names]:
                for sub in self._subs.pop(name):
                    node.destroy_subscription(sub)
                node.destroy_publisher(self._pubs.pop(name))
            for name in sorted(names - set(self._subs)):
                self._subs[name] = (
                    node.create_subscription(PoseStamped, f"{name}/pose",
                                             lambda msg, n=name: self._on_pose(n, msg), DEPTH),
                    node.create_subscription(Bool, f"{name}/grasp", lambda msg, n=name: self._on_grasp(n, msg), DEPTH))
                self._pubs[name] = node.create_publisher(WrenchStamped, f"{name}/wrench", DEPTH)

    def _on_pose(self, name: str, msg: PoseStamped) -> None:
        item = self.node.sim.control.get(name)
        if not isinstance(item, Collider):
            self.unknown += 1
            return
        self._track(name, item)
        frame = msg.header.frame_id.lstrip("/")
        sim_frame = str(self.node.sim.params.output_frame_id).lstrip("/")
        if frame and frame != sim_frame and frame != item.parent_frame.lstrip("/"):
            item.refused["unknown_frame"] += 1
            self.node.get_logger().warning(
                f"{name}/pose: frame '{frame}' is neither '{sim_frame}' nor the collider's parent frame "
                "(no tf lookup for collider poses)", throttle_duration_sec=5.0)
            return
        p, q = msg.pose.position, msg.pose.orientation
        try:
            item.accept_pose((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), stamp_seconds(msg.header.stamp))
        except PoseRefused as exc:
            self.node.get_logger().warning(f"{name}/pose refused: {exc}", throttle_duration_sec=5.0)

    def _on_grasp(self, name: str, msg: Bool) -> None:
        item = self.node.sim.control.get(name)
        if isinstance(item, Collider):
            item.set_grasp(bool(msg.data))
        else:
            self.unknown += 1

    def _track(self, name: str, item: Collider) -> None:
        """Keep the counts of a collider object that was replaced (reset, re-declared)."""
        old = self._seen.get(name)
        if old is not item:
            if old is not None:
                for r in REFUSALS:
                    self._refused_gone[r] += old.refused[r]
                self._accepted_gone += old.accepted
            self._seen[name] = item

    # -- diagnostics ----------------------------------------------------------------------------
    def diagnostics(self) -> dict:
        """The /diagnostics values of the colliders (docs/NODE.md)."""
        items = self.colliders()
        for name, item in items.items():
            self._track(name, item)
        refused = dict(self._refused_gone)
        accepted = self._accepted_gone
        for item in self._seen.values():
            accepted += item.accepted
            for r in REFUSALS:
                refused[r] += item.refused[r]
        wrenches = self._last
        return {
            "colliders": len(items),
            "colliders_touching": sum(w.touching for w in wrenches.values()),
            "colliders_holding": sum(w.held for w in wrenches.values()),
            "collider_contacts": " ".join(f"{n}:{w.touching}/{w.held}" for n, w in wrenches.items()),
            "collider_poses_accepted": accepted,
            "collider_poses_refused": sum(refused.values()) + self.unknown,
            **{f"collider_poses_refused_{r}": refused[r] for r in REFUSALS},
            "collider_poses_unknown_collider": self.unknown,
        }
