"""The node's side of the kinematic colliders (`csm_ros.solver.colliders`).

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

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from std_msgs.msg import Bool

from csm_ros.scenes.colliders import colliders_from_text  # noqa: F401 - the node's parameter
from csm_ros.solver.colliders import REFUSALS, Collider, PoseRefused

#: QoS depth of the pose and grasp subscriptions and the wrench publishers.
DEPTH = 10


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
        """After a step: one WrenchStamped per collider."""
        stage = sim.solver.collider_stage
        if stage is None or not stage.count:
            self._last = {}
            return
        wrenches = self._last = stage.wrenches()
        with self._lock:
            pubs = dict(self._pubs)
        t = self.node._header().stamp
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
