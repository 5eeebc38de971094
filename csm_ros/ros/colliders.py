"""The node's side of the kinematic colliders (`csm_ros.solver.contact.colliders`).

For every collider of the running simulation (declared in the scene, in the ``colliders``
parameter, on the ``interaction`` topic or on ``colliders/add``) the node has

* ``<collider>/pose`` (geometry_msgs/PoseStamped, subscribed): pose samples in the simulation
  frame (``output.frame_id``, the collider's ``parent_frame`` or an empty frame_id), stamped in
  simulation time (a zero stamp: reach the pose at the end of the next step). Samples that are
  not finite, in an unknown frame, older than the last accepted one or too far in the future
  are refused and counted (/diagnostics ``collider_poses_refused*``).
* TF instead of the pose topic for a collider with ``pose_source: tf``, where tf2_ros is
  importable (not on the pip path): its ``frame_id`` is looked up in the simulation frame
  (the latest transform, never blocking) on the executor thread, ``collider_poses.tf_rate`` times a
  second (`poll_tf`); a transform that is new (another stamp, or another value of a static
  one) becomes a pose sample, checked like those of the topic; a lookup that fails (unknown
  frame, no connection) counts as ``unknown_frame``. Without tf2_ros such a collider stays
  where it was declared (one warning).
* ``<collider>/twist`` (geometry_msgs/TwistStamped, subscribed): the velocity of the collider
  frame's origin and its angular velocity in the simulation frame, in force from its stamp;
  while one is in force, the contacts see the collider's surface move with the newest twist
  instead of the velocity of its poses (`twist_sample`). Refused and counted like poses (not finite,
  unknown frame, out of order, far future: /diagnostics ``collider_twists_refused*``).
* ``<collider>/grasp`` (std_msgs/Bool, subscribed): grasp on / off.
* ``<collider>/wrench`` (geometry_msgs/WrenchStamped, published for every step): the net force
  [N] and torque [N m] (about the collider frame's origin) the body exerted on the collider over
  the step, in the collider's frame (``frame_id``: the collider's frame_id), stamped with the
  simulation time at the step's end. The wrenches travel from the device beside the step
  mirror's rows (no host read between steps): on a GPU a step's wrench is published up to
  `mirror.MAX_LEAD` steps late, always with that step's stamp.

``colliders/add`` (visualization_msgs/Marker, subscribed) declares a collider with a standard
message (moveit_msgs/CollisionObject, which carries shape_msgs shapes with a name, is not on
the pip path; no message there carries a name, a frame and a shape_msgs shape): ``ns`` is its
name, ``header.frame_id`` its parent frame, ``pose`` its initial pose, CUBE / SPHERE / CYLINDER
/ TRIANGLE_LIST / MESH_RESOURCE (file:// only) its shape (`spec_from_marker`), ``text`` an
optional YAML mapping of its other fields (grasp, friction, frame_id, pose_source, ...);
action DELETE removes it. Taken, refused and counted with the ``interaction`` commands.

Subscriptions, publishers and the TF timer are made and destroyed on the executor thread (a
guard condition the simulation thread triggers when the collider set changed), so entity
changes never race the executor's wait set.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from geometry_msgs.msg import Point, PoseStamped, Quaternion, TwistStamped, WrenchStamped
from std_msgs.msg import Bool, ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.ros.commands import CommandError, InteractionCommand
from csm_ros.ros.stream import stamp
from csm_ros.solver.contact.colliders import REFUSALS, TWIST_REFUSALS, Collider, PoseRefused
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


def _frame_refusal(item: Collider, frame: str, sim_frame: str, topic: str) -> str | None:
    """Why a sample stamped in `frame` cannot be taken (None: it can): the frame must be the
    simulation frame, the collider's parent frame or empty (no tf lookup for samples)."""
    frame, sim_frame = frame.lstrip("/"), sim_frame.lstrip("/")
    if frame and frame != sim_frame and frame != item.parent_frame.lstrip("/"):
        return (f"{topic}: frame '{frame}' is neither '{sim_frame}' nor the collider's parent frame "
                "(no tf lookup for collider samples)")
    return None


def twist_sample(item: Collider, msg: TwistStamped, sim_frame: str) -> None:
    """Give `item` the twist of `msg` (raises `PoseRefused`, counted in ``item.twist_refused``)."""
    reason = _frame_refusal(item, msg.header.frame_id, sim_frame, "twist")
    if reason is not None:
        item.twist_refused["unknown_frame"] += 1
        raise PoseRefused("unknown_frame", reason)
    v, w = msg.twist.linear, msg.twist.angular
    item.accept_twist((v.x, v.y, v.z), (w.x, w.y, w.z), stamp_seconds(msg.header.stamp))


def poll_tf(colliders: dict, lookup, sim_frame: str, taken: dict) -> list[str]:
    """One round of TF lookups: every collider with pose_source tf gets the latest transform
    of its frame_id in `sim_frame` as a pose sample, if it is new (`taken`: name -> the last
    transform taken, updated here). `lookup`: a `frames.TfLookup`. Returns the reasons of the
    refusals (counted on the colliders: a failed lookup as unknown_frame)."""
    out = []
    for name, item in colliders.items():
        if item.pose_source != "tf":
            continue
        try:
            msg = lookup.stamped(sim_frame, item.frame_id or name)
        except CommandError as e:
            item.refused["unknown_frame"] += 1
            out.append(f"{name}: {e}")
            continue
        t, q = msg.transform.translation, msg.transform.rotation
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec, t.x, t.y, t.z, q.x, q.y, q.z, q.w)
        if taken.get(name) == key:
            continue  # nothing new since the last round
        taken[name] = key
        try:
            item.accept_pose((t.x, t.y, t.z), (q.x, q.y, q.z, q.w), stamp_seconds(msg.header.stamp))
        except PoseRefused as exc:
            out.append(f"{name} (tf): {exc}")
    return out


#: visualization_msgs/Marker types -> collider shapes (`spec_from_marker`).
MARKER_SHAPES = {Marker.CUBE: "box", Marker.SPHERE: "sphere", Marker.CYLINDER: "cylinder",
                 Marker.TRIANGLE_LIST: "mesh", Marker.MESH_RESOURCE: "mesh"}


def spec_from_marker(msg: Marker) -> InteractionCommand:
    """The interaction command of a ``colliders/add`` message (module docstring): a collider
    mapping for `csm_ros.spec.colliders.validate_collider` (checked when it is applied), or its
    removal. Raises CommandError for what no collider can be made of."""
    import yaml

    name = msg.ns
    if msg.action == Marker.DELETE:
        if not name:
            raise CommandError("colliders/add: DELETE needs the collider's name in ns")
        return InteractionCommand({}, remove=name)
    if msg.action not in (Marker.ADD, Marker.MODIFY):
        raise CommandError(f"colliders/add: action {msg.action} is not ADD (0) or DELETE (2)")
    if msg.type not in MARKER_SHAPES:
        raise CommandError(f"colliders/add: marker type {msg.type} is not a collider shape (CUBE 1, SPHERE 2, "
                           "CYLINDER 3, TRIANGLE_LIST 11, MESH_RESOURCE 10)")
    extra = {}
    if msg.text.strip():
        try:
            extra = yaml.safe_load(msg.text)
        except yaml.YAMLError as exc:
            raise CommandError(f"colliders/add: text is not valid YAML: {str(exc).splitlines()[0]}") from None
        if not isinstance(extra, dict):
            raise CommandError("colliders/add: text must be a mapping of collider fields")
        for k in ("type", "name", "shape", "dimensions", "position", "orientation", "parent_frame", "vertices",
                  "triangles", "mesh"):
            if k in extra:
                raise CommandError(f"colliders/add: '{k}' comes from the marker itself, not from text")
    sx, sy, sz = msg.scale.x, msg.scale.y, msg.scale.z
    shape = MARKER_SHAPES[msg.type]
    spec = {"type": "collider", "name": name, "shape": shape, "parent_frame": msg.header.frame_id,
            "position": [msg.pose.position.x, msg.pose.position.y, msg.pose.position.z],
            "orientation": [msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
                            msg.pose.orientation.w]}
    if shape == "box":
        spec["dimensions"] = [sx, sy, sz]
    elif shape == "sphere":
        if not sx == sy == sz:
            raise CommandError(f"colliders/add: a SPHERE marker needs scale x = y = z (an ellipsoid is no collider "
                               f"shape), got {[sx, sy, sz]}")
        spec["dimensions"] = [0.5 * sx]
    elif shape == "cylinder":
        if sx != sy:
            raise CommandError(f"colliders/add: a CYLINDER marker needs scale x = y (a circular section), got "
                               f"{[sx, sy]}")
        spec["dimensions"] = [sz, 0.5 * sx]
    else:
        if not sx == sy == sz:
            raise CommandError(f"colliders/add: a mesh marker needs a uniform scale, got {[sx, sy, sz]}")
        spec["scale"] = sx
        if msg.type == Marker.TRIANGLE_LIST:
            if not msg.points or len(msg.points) % 3:
                raise CommandError(f"colliders/add: TRIANGLE_LIST needs 3 points per triangle, got {len(msg.points)}")
            spec["vertices"] = [[p.x, p.y, p.z] for p in msg.points]
            spec["triangles"] = np.arange(len(msg.points)).reshape(-1, 3).tolist()
        else:
            uri = msg.mesh_resource
            if not uri.startswith("file://"):
                raise CommandError(f"colliders/add: mesh_resource must be a file:// URI, got {uri!r}")
            spec["mesh"] = uri[len("file://"):]
    return InteractionCommand({**spec, **extra})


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
        self._twist_refused_gone = {r: 0 for r in TWIST_REFUSALS}
        self._twists_gone = 0
        #: the TF lookup of `poll_tf` (None: the node's, where tf2_ros is importable)
        self.lookup = None
        self._tf_timer = None
        self._tf_taken: dict = {}
        self._tf_warned = False
        self._seen: dict[str, Collider] = {}
        self._last: dict = {}  # the wrenches of the last step (simulation thread)
        self._marker_wall = 0.0
        self._marker_slots = 0  # marker ids in use (collider slots * MARKERS_PER_COLLIDER)
        self._guard = node.create_guard_condition(self._update_entities)
        node.create_subscription(Marker, "colliders/add", self._on_add, DEPTH)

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
        names = tuple((n, c.pose_source) for n, c in self.colliders().items())
        if names != self._names:
            self._names = names
            self._guard.trigger()

    def publish(self, sim) -> None:
        """After a step: one WrenchStamped per collider, and their markers (at most every
        `MARKER_PERIOD`, while fracture_markers has subscribers)."""
        self._publish_markers(sim)
        stage = sim.solver.collider_stage
        if stage is None:
            self._last = {}
            return
        arrived = stage.take_arrived()  # (the steps whose rows came back: no wait, no device read)
        if not stage.count:
            self._last = {}
        elif arrived:
            self._last = arrived[-1].wrenches
        with self._lock:
            pubs = dict(self._pubs)
        for step in arrived:
            t = stamp(step.time)
            for name, w in step.wrenches.items():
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
        names = {n for n, _ in self._names}
        tf = any(source == "tf" for _, source in self._names)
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
                    node.create_subscription(TwistStamped, f"{name}/twist",
                                             lambda msg, n=name: self._on_twist(n, msg), DEPTH),
                    node.create_subscription(Bool, f"{name}/grasp", lambda msg, n=name: self._on_grasp(n, msg), DEPTH))
                self._pubs[name] = node.create_publisher(WrenchStamped, f"{name}/wrench", DEPTH)
        if tf and self._tf_timer is None:
            rate = float(node.runner.snapshot.params.collider_poses_tf_rate)
            self._tf_timer = node.create_timer(1.0 / rate, self._poll_tf)
        elif not tf and self._tf_timer is not None:
            node.destroy_timer(self._tf_timer)
            self._tf_timer = None

    def _poll_tf(self) -> None:
        lookup = self.lookup if self.lookup is not None else self.node._lookup()
        log = self.node.get_logger()
        if lookup is None:
            if not self._tf_warned:
                self._tf_warned = True
                log.warning("colliders with pose_source tf stay where they were declared: tf2_ros is not "
                            "importable (no tf2 wheels on the pip path); publish their <collider>/pose instead")
            return
        colliders = self.colliders()
        for name, item in colliders.items():
            self._track(name, item)
        for reason in poll_tf(colliders, lookup, self._sim_frame(), self._tf_taken):
            log.warning(f"collider pose refused: {reason}", throttle_duration_sec=5.0)

    def _on_add(self, msg: Marker) -> None:
        self.node._take("interaction", lambda: spec_from_marker(msg))

    def _sim_frame(self) -> str:
        """The simulation frame (`output.frame_id`) as the last snapshot has it."""
        return str(self.node.runner.snapshot.params.output_frame_id)

    def _sample_target(self, name: str) -> Collider | None:
        """The collider a sample on one of `name`'s topics is for (None, counted: it is gone)."""
        item = self.node.sim.control.get(name)
        if not isinstance(item, Collider):
            self.unknown += 1
            return None
        self._track(name, item)
        return item

    def _on_twist(self, name: str, msg: TwistStamped) -> None:
        item = self._sample_target(name)
        if item is None:
            return
        try:
            twist_sample(item, msg, self._sim_frame())
        except PoseRefused as exc:
            self.node.get_logger().warning(f"{name}/twist refused: {exc}", throttle_duration_sec=5.0)

    def _on_pose(self, name: str, msg: PoseStamped) -> None:
        item = self._sample_target(name)
        if item is None:
            return
        reason = _frame_refusal(item, msg.header.frame_id, self._sim_frame(), f"{name}/pose")
        if reason is not None:
            item.refused["unknown_frame"] += 1
            self.node.get_logger().warning(reason, throttle_duration_sec=5.0)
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
                for r in TWIST_REFUSALS:
                    self._twist_refused_gone[r] += old.twist_refused[r]
                self._accepted_gone += old.accepted
                self._twists_gone += old.twists_accepted
            self._seen[name] = item

    # -- diagnostics ----------------------------------------------------------------------------
    def diagnostics(self) -> dict:
        """The /diagnostics values of the colliders (docs/NODE.md)."""
        items = self.colliders()
        for name, item in items.items():
            self._track(name, item)
        refused, twist_refused = dict(self._refused_gone), dict(self._twist_refused_gone)
        accepted, twists = self._accepted_gone, self._twists_gone
        for item in self._seen.values():
            accepted += item.accepted
            twists += item.twists_accepted
            for r in REFUSALS:
                refused[r] += item.refused[r]
            for r in TWIST_REFUSALS:
                twist_refused[r] += item.twist_refused[r]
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
            "collider_twists_accepted": twists,
            "collider_twists_refused": sum(twist_refused.values()),
            **{f"collider_twists_refused_{r}": twist_refused[r] for r in TWIST_REFUSALS},
        }
