"""Kinematic colliders attached to frames: a robot's links touching, pushing and grasping bodies.

A `Collider` is a sphere, capsule, box or cylinder (shape_msgs/SolidPrimitive dimensions, as
MoveIt's collision objects use) in its own frame, whose pose in the simulation frame comes from
pose samples (`Collider.accept_pose`: a geometry_msgs/PoseStamped per collider on the node).
Colliders are named interactions of the `Control` (added, replaced and removed like planes);
their poses and grasp flags change without changing the interaction set, so the captured step
stays valid: before each step `ColliderStage.prepare` writes every collider's track (the segment
between its last two samples), the twist in force and the grasp flag into the step's slot of
a ring of sample rows in host memory that the captured step reads (pinned on a GPU,
`step.mapped`: no copy operation; `collider_motion` first brings the slot into device memory
with all its loads in flight at once), and the captured step itself turns them into the
step's start and end poses, velocities and broad-phase bounds
(`kernels.colliders.collider_motion`): the host does no per-collider arithmetic per step.

Motion: the pose at simulated time t interpolates the last two accepted samples (linear in
position, normalised linear in orientation) and holds the newest after its stamp. A sample
without a stamp, or stamped no later than the newest one and the current time (a late
sample), is reached at the end of the next step from where the collider is then, so a late
pose stream still moves the collider with a velocity instead of making it jump. A step moves
a collider from its pose at the step's start to its pose at the step's end with the constant
velocity that implies; substeps see the interpolated pose (`kernels/colliders.py`).

Samples are refused (`PoseRefused`, counted per reason in `Collider.refused`) when a value is
not finite, the orientation cannot be normalised, the frame is not the collider's parent frame,
the stamp is older than the newest accepted one, or the stamp lies more than `max_future`
seconds after the current simulated time.

Velocity: the contacts see the collider's surface move with the linear and angular velocity
of the step's poses, or, while a twist sample is in force (`Collider.accept_twist`: a
geometry_msgs/TwistStamped per collider on the node), with the newest twist stamped at or
before the step's end (the poses still place it). Twists are refused and counted like poses
(`Collider.twist_refused`).

Feedback: the momentum the body's particles gave each collider over the step and its moment
about the collider frame's origin (device float64 sums), divided by the step length: the net
force and torque the body exerted. The host never reads them between steps: the end of every
step writes each collider's row of the step's slot of a ring (`WRENCH_COLUMNS`, one slot per
row of the step mirror, `step.mirror`) that lies in pinned host memory on a GPU (`step.mapped`:
the captured step writes it where the host reads it); when the solver adopts the step's mirror
row (on a GPU up to `mirror.MAX_LEAD` steps later, on the CPU at once) the stage reads the
step's slot (`adopt`) and keeps it, with the step's index and end time, for `take_arrived` and
`wrenches`.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.step import host_threads
from csm_ros.solver.step.mapped import HostMapped
from csm_ros.solver.step.mirror import MIRROR_ROWS

#: Shape names -> kernel codes (`kernels/colliders.py`).
SHAPES = {"sphere": 0, "capsule": 1, "box": 2, "cylinder": 3, "mesh": 4}
#: Dimensions per shape, SolidPrimitive order: box [x, y, z] full lengths; sphere [radius];
#: cylinder [height, radius] along z; capsule [height of the cylindrical part, radius].
SHAPE_DIMENSIONS = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2, "mesh": 0}
#: Refusal reasons of pose samples.
REFUSALS = ("not_finite", "bad_orientation", "unknown_frame", "out_of_order", "future")
#: Refusal reasons of twist samples.
TWIST_REFUSALS = ("not_finite", "unknown_frame", "out_of_order", "future")
#: Twist samples kept per collider (the newest; older ones stop mattering once a newer one is in force).
MAX_TWISTS = 16
#: Steps whose wrenches `ColliderStage.take_arrived` keeps for a reader that has not taken them.
ARRIVED_KEPT = 2 * MIRROR_ROWS
#: The swept test follows a collider's straight relative motion up to this many times its
#: thinnest half-size per substep (sphere tracing), and its rotation while the turn of its
#: farthest point stays within `SUBSTEP_TURN_LIMIT` thinnest half-sizes (the path between the
#: substep's poses is taken straight); past either a warning is logged once per collider.
SUBSTEP_MOTION_LIMIT = 16.0
#: `Collider.track`: the stamps [s] of the segment's first and second pose, then each pose's
#: position [m] and quaternion (xyzw) at these offsets
T_A, T_B, P_A, Q_A, P_B, Q_B = 0, 1, 2, 5, 9, 12
TRACK_COLUMNS = 16
SUBSTEP_TURN_LIMIT = 1.0


class PoseRefused(ValueError):
    """A pose sample was refused; `reason` is one of `REFUSALS`."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def half_size(shape: str, dimensions) -> np.ndarray:
    """The kernel's size vector [m] (see `kernels.colliders.ColliderTable`)."""
    d = [float(x) for x in dimensions]
    if shape == "box":
        return 0.5 * np.asarray(d, np.float64)
    if shape == "sphere":
        return np.array([d[0], 0.0, 0.0])
    return np.array([d[1], 0.5 * d[0], 0.0])  # cylinder, capsule: [height, radius]


def thinnest(shape: str, dimensions) -> float:
    """The smallest half-size [m] of a shape (what a per-substep motion is compared with)."""
    s = half_size(shape, dimensions)
    if shape == "box":
        return float(s.min())
    if shape == "cylinder":
        return float(min(s[0], s[1]))
    return float(s[0])


def extent(shape: str, dimensions) -> float:
    """Distance [m] from the collider's origin to its farthest surface point."""
    s = half_size(shape, dimensions)
    if shape == "box":
        return float(np.linalg.norm(s))
    if shape == "sphere":
        return float(s[0])
    if shape == "capsule":
        return float(s[0] + s[1])
    return float(math.hypot(s[0], s[1]))


def _quat(value) -> np.ndarray:
    q = np.asarray(value, np.float64).reshape(4)
    return q


@dataclass
class Collider:
    """A kinematic shape attached to a frame.

    Attributes:
        shape: one of `SHAPES`.
        dimensions: SolidPrimitive dimensions [m] (`SHAPE_DIMENSIONS`).
        position, orientation: the initial pose in the simulation frame [m], quaternion x y z w.
        frame_id: the collider's own frame (its wrench is stamped in it; default: its name).
        parent_frame: the frame poses must be given in ("": any, else the simulation frame).
        grasp: holds the particles it touches while on (`set_grasp`).
        friction, restitution: contact coefficients [1].
        max_future: pose and twist stamps more than this after the current simulated time are refused [s].
        pose_source: "topic" or "tf" (`csm_ros.spec.colliders.POSE_SOURCES`; the node's business:
            "tf" makes it follow its frame_id).
        refused: refused pose samples per reason.
        twist_refused, twists_accepted: refused twist samples per reason, accepted twist samples.
    """

    shape: str
    dimensions: tuple
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    frame_id: str = ""
    parent_frame: str = ""
    grasp: bool = False
    friction: float = 0.5
    restitution: float = 0.0
    max_future: float = 1.0
    #: shape "mesh": vertices [V, 3] [m] in the collider frame and triangles [T, 3] (indices) of a
    #: closed, consistently wound mesh
    vertices: np.ndarray | None = None
    triangles: np.ndarray | None = None
    pose_source: str = "topic"

    def __post_init__(self):
        q = _quat(self.orientation)
        self.position = np.asarray(self.position, np.float64).reshape(3)
        self.orientation = q / np.linalg.norm(q)
        self.refused = {r: 0 for r in REFUSALS}
        self.twist_refused = {r: 0 for r in TWIST_REFUSALS}
        self.twists_accepted = 0
        #: accepted twist samples, oldest first: (time [s], linear [m/s], angular [rad/s]), world frame
        self.twists: list = []
        if self.shape == "mesh":
            self.vertices = np.asarray(self.vertices, np.float64).reshape(-1, 3)
            self.triangles = np.asarray(self.triangles, np.int64).reshape(-1, 3)
            box = 0.5 * (self.vertices.max(0) - self.vertices.min(0))
            self.size = box
            self.extent = float(np.linalg.norm(self.vertices, axis=1).max())
            self.thinnest = float(box.min())
        else:
            self.size = half_size(self.shape, self.dimensions)
            self.extent = extent(self.shape, self.dimensions)
            self.thinnest = thinnest(self.shape, self.dimensions)
        #: the motion: the segment between the last two accepted samples, `TRACK_COLUMNS` floats
        #: (replaced whole by `accept_pose`, perhaps on another thread; read by the stage's `prepare`)
        start = (*self.position.tolist(), *self.orientation.tolist())
        self.track = (-math.inf, -math.inf, *start, *start)
        self.accepted = 0
        self.now = 0.0  # simulated time of the last step boundary [s] (set by the stage)
        self.step_dt = 0.0  # step and substep length of the last step [s] (set by the stage)
        self.substep = 0.0
        self.warned_fast = False

    # -- commands ------------------------------------------------------------------------------
    def accept_pose(self, position, orientation, stamp: float | None = None, frame: str | None = None) -> None:
        """Take a pose sample (simulation frame, at simulated time `stamp` [s]; None, or a stamp
        not ahead of the collider's newest sample and of now: reach it at the end of the next
        step, from where the collider is now). Raises `PoseRefused` (and counts it) when
        refused. Warns once when the motion is faster than the swept test follows."""
        try:
            p, q, t = self._check(position, orientation, stamp, frame)
        except PoseRefused as exc:
            self.refused[exc.reason] += 1
            raise
        track = self.track
        t_prev = max(track[T_B], self.now)
        if t is not None and t > t_prev:  # from its pose then (its newest sample's) to the new one
            p_prev, q_prev = track[P_B:P_B + 3], track[Q_B:Q_B + 4]
            duration = t - t_prev
        else:  # unstamped or not ahead: from its pose now, reached at the end of the next step
            p_now, q_now = self.pose_at(self.now)
            p_prev, q_prev = tuple(p_now.tolist()), tuple(q_now.tolist())
            t_prev, t, duration = self.now, self.now + self.step_dt, self.step_dt
        dot = sum(a * b for a, b in zip(q, q_prev))
        if dot < 0.0:  # the same rotation, on the interpolation's side
            q, dot = tuple(-v for v in q), -dot
        self.track = (t_prev, t, *p_prev, *q_prev, *p, *q)
        self.accepted += 1
        self._warn_if_fast(math.dist(p, p_prev), 2.0 * math.acos(min(1.0, dot)), duration)

    def _check(self, position, orientation, stamp, frame):
        """(position, unit quaternion, stamp or None) of a valid sample; else `PoseRefused`."""
        try:
            px, py, pz = (float(v) for v in position)
            qx, qy, qz, qw = (float(v) for v in orientation)
            t = None if stamp is None else float(stamp)
        except (TypeError, ValueError, OverflowError):
            raise PoseRefused("not_finite", "pose: expected 3 + 4 numbers and a numeric stamp") from None
        values = (px, py, pz, qx, qy, qz, qw, 0.0 if t is None else t)
        if not all(map(math.isfinite, values)):
            raise PoseRefused("not_finite", f"pose: values must be finite (position {[px, py, pz]}, "
                                            f"orientation {[qx, qy, qz, qw]}, stamp {t})")
        if max(abs(px), abs(py), abs(pz)) > 1.0e6:
            raise PoseRefused("not_finite", f"pose: |position| must be <= 1e6 m, got {[px, py, pz]}")
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not 0.5 < n < 2.0:
            raise PoseRefused("bad_orientation", f"pose: orientation must be a unit quaternion, norm {n:g}")
        if frame is not None and self.parent_frame and frame not in ("", self.parent_frame):
            raise PoseRefused("unknown_frame", f"pose: frame '{frame}' is not '{self.parent_frame}' "
                                               "(no transform to it)")
        if t is not None:
            if t < self.track[T_B]:
                raise PoseRefused("out_of_order", f"pose: stamp {t:.6f} s is older than the last accepted "
                                                  f"{self.track[T_B]:.6f} s")
            if t > self.now + self.max_future:
                raise PoseRefused("future", f"pose: stamp {t:.6f} s is more than {self.max_future:g} s after "
                                            f"the simulated time {self.now:.6f} s")
        return (px, py, pz), (qx / n, qy / n, qz / n, qw / n), t

    def accept_twist(self, linear, angular, stamp: float | None = None, frame: str | None = None) -> None:
        """Take a twist sample: the linear velocity [m/s] of the collider frame's origin and its
        angular velocity [rad/s], both in the simulation frame, in force from simulated time
        `stamp` [s] (None: from the next step) until a newer one. Raises `PoseRefused` (and
        counts it in `twist_refused`) when refused: not finite, another frame than the parent
        frame, older than the newest accepted twist, more than `max_future` ahead."""
        try:
            lin = np.array([float(v) for v in linear], np.float64).reshape(3)
            ang = np.array([float(v) for v in angular], np.float64).reshape(3)
            t = None if stamp is None else float(stamp)
        except (TypeError, ValueError, OverflowError):
            self.twist_refused["not_finite"] += 1
            raise PoseRefused("not_finite", "twist: expected 3 + 3 numbers and a numeric stamp") from None
        reason = None
        if not (np.isfinite(lin).all() and np.isfinite(ang).all() and (t is None or math.isfinite(t))):
            reason = "not_finite", f"twist: values must be finite (linear {lin.tolist()}, angular {ang.tolist()}, stamp {t})"
        elif max(np.abs(lin).max(), np.abs(ang).max()) > 1.0e6:
            reason = "not_finite", f"twist: |value| must be <= 1e6, got linear {lin.tolist()}, angular {ang.tolist()}"
        elif frame is not None and self.parent_frame and frame not in ("", self.parent_frame):
            reason = "unknown_frame", f"twist: frame '{frame}' is not '{self.parent_frame}' (no transform to it)"
        elif t is not None and self.twists and t < self.twists[-1][0]:
            reason = "out_of_order", (f"twist: stamp {t:.6f} s is older than the last accepted "
                                      f"{self.twists[-1][0]:.6f} s")
        elif t is not None and t > self.now + self.max_future:
            reason = "future", (f"twist: stamp {t:.6f} s is more than {self.max_future:g} s after the simulated "
                                f"time {self.now:.6f} s")
        if reason is not None:
            self.twist_refused[reason[0]] += 1
            raise PoseRefused(*reason)
        t = self.now if t is None else t
        self.twists = (self.twists + [(t, lin, ang)])[-MAX_TWISTS:]
        self.twists_accepted += 1

    def twist_at(self, t: float):
        """(linear [m/s], angular [rad/s]) of the newest twist stamped at or before t [s]; None
        if none is in force yet (its velocity then comes from its poses)."""
        twists = self.twists
        due = [w for w in twists if w[0] <= t + 1e-12]
        if not due:
            return None
        if len(due) > 1:  # the older ones no longer matter
            self.twists = twists[len(due) - 1:]
        return due[-1][1], due[-1][2]

    def set_grasp(self, on: bool) -> None:
        """Grasp on: hold what it touches from the next step; off: release what it holds."""
        self.grasp = bool(on)

    # -- motion --------------------------------------------------------------------------------
    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], unit quaternion xyzw) at simulated time t [s] (the host's copy of
        what `kernels.colliders.track_pose` computes on the device for the step)."""
        track = self.track  # (replaced whole by `accept_pose`, perhaps on another thread)
        pa, qa = np.array(track[P_A:P_A + 3]), np.array(track[Q_A:Q_A + 4])
        pb, qb = np.array(track[P_B:P_B + 3]), np.array(track[Q_B:Q_B + 4])
        if t >= track[T_B]:
            return pb, qb
        if t <= track[T_A]:
            return pa, qa
        a = (t - track[T_A]) / (track[T_B] - track[T_A])
        q = (1.0 - a) * qa + a * qb
        return (1.0 - a) * pa + a * pb, q / np.linalg.norm(q)

    def _warn_if_fast(self, distance: float, turn: float, duration: float) -> None:
        """Warn once when a segment moves `distance` [m] and turns `turn` [rad] in `duration`
        [s] faster than the swept test follows at the substep length of the last step."""
        h = self.substep
        if self.warned_fast or h <= 0.0 or duration <= 0.0:
            return
        move, sweep = distance / duration * h, turn / duration * h * self.extent
        if move > SUBSTEP_MOTION_LIMIT * self.thinnest or sweep > SUBSTEP_TURN_LIMIT * self.thinnest:
            self.warned_fast = True
            warnings.warn(f"collider '{self.frame_id or self.shape}' moves {move:.3g} m and turns {sweep:.3g} m per "
                          f"substep, past what the swept test follows ({SUBSTEP_MOTION_LIMIT:g} and "
                          f"{SUBSTEP_TURN_LIMIT:g} x its thinnest half-size {self.thinnest:.3g} m): thin bodies may "
                          "pass through it (raise solver.substeps or slow it down)", RuntimeWarning, stacklevel=3)


def collider_from_spec(spec: dict) -> Collider:
    """The `Collider` of a validated scene dict (`csm_ros.spec.colliders`)."""
    return Collider(spec["shape"], tuple(spec["dimensions"]), np.asarray(spec["position"], np.float64),
                    np.asarray(spec["orientation"], np.float64), spec["frame_id"] or spec["name"],
                    spec["parent_frame"], bool(spec["grasp"]), float(spec["friction"]),
                    float(spec["restitution"]), float(spec["max_future"]), spec.get("vertices"),
                    spec.get("triangles"), spec.get("pose_source", "topic"))


def rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v [.., 3] expressed in the frame of orientation q (xyzw)."""
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return np.asarray(v) @ r


class Wrench:
    """What the body exerted on one collider over the last step.

    Attributes:
        force, torque: world frame [N], [N m] (torque about the collider frame's origin).
        force_local, torque_local: the same in the collider's frame at the step's end.
        impulse, angular_impulse: force and torque times the step length [N s], [N m s].
        touching: particles touching or held in the step's last substep.
        held: particles the collider holds (grasp).
    """

    def __init__(self, impulse, angular_impulse, touching, held, dt, orientation):
        self.impulse, self.angular_impulse = impulse, angular_impulse
        self.force, self.torque = impulse / dt, angular_impulse / dt
        self.force_local, self.torque_local = rotate_inv(orientation, self.force), rotate_inv(orientation, self.torque)
        self.touching, self.held = int(touching), int(held)


@dataclass
class StepWrenches:
    """The wrenches of one step: its index, its simulated end time [s] and, per collider name,
    its `Wrench`."""

    step: int
    time: float
    wrenches: dict


class ColliderStage:
    """Device tables and per-particle grasp state of the colliders (the solver's collider stage)."""

    def __init__(self, model):
        from csm_ros.solver.commands.interactions import _Table

        self.model = model
        d = model.device
        k = model.precision.kernels("colliders")
        self.kernels = k
        self.table = _Table(d, k.ColliderTable)
        self.names: list[str] = []
        self.items: list[Collider] = []
        self.capacity = 0
        self._allocate_colliders(4)
        self._allocate_particles()
        self._state_id = None
        self._dt = None
        self._in_flight: deque = deque()  # (step, end time, dt, names, the wrench ring's host view)
        self._arrived: deque = deque(maxlen=ARRIVED_KEPT)  # StepWrenches not taken yet, oldest first
        self.latest: StepWrenches | None = None  # the newest step whose wrenches arrived

    @property
    def count(self) -> int:
        return len(self.items)

    def _allocate_colliders(self, capacity: int) -> None:
        d, real = self.model.device, self.model.precision.real
        self.capacity = capacity
        # one row per collider and one for the box around their motion (the step's times)
        self.motion = wp.zeros((capacity + 1, self.kernels.MOTION_COLUMNS), dtype=real, device=d)
        # the sample rows of the last MIRROR_ROWS steps (slot step % MIRROR_ROWS), written by the
        # host and read by the captured step where they lie (`step.mapped`): a step's kernel may
        # still be queued (the host runs up to MAX_LEAD steps ahead) when the next rows are written
        self.sample_ring = HostMapped((MIRROR_ROWS, capacity + 1, self.kernels.SAMPLE_COLUMNS), wp.float64, d)
        # this step's rows in device memory (`collider_motion` stages them)
        self.samples = wp.zeros((capacity + 1, self.kernels.SAMPLE_COLUMNS), dtype=wp.float64, device=d)
        self.impulse = wp.zeros(capacity, dtype=wp.vec3d, device=d)
        self.moment = wp.zeros(capacity, dtype=wp.vec3d, device=d)
        self.touching = wp.zeros(capacity, dtype=int, device=d)
        self.held = wp.zeros(capacity, dtype=int, device=d)
        # the wrench rows of the last MIRROR_ROWS steps (slot step % MIRROR_ROWS), written by the
        # captured step where the host reads them (`step.mapped`)
        self.wrench_ring = HostMapped((MIRROR_ROWS, capacity, self.kernels.WRENCH_COLUMNS), wp.float64, d)

    def _allocate_particles(self) -> None:
        m = self.model
        N = m.particle_capacity
        old = getattr(self, "grasp_slot", None)
        slot = wp.zeros(N, dtype=int, device=m.device)
        local = wp.zeros(N, dtype=m.precision.vec3, device=m.device)
        if old is not None:
            n = min(N, old.shape[0])
            wp.copy(slot, old, count=n)
            wp.copy(local, self.grasp_local, count=n)
        self.grasp_slot, self.grasp_local = slot, local

    def fit_capacity(self) -> None:
        """The particle buffers follow the model's capacity (outside the captured step)."""
        if self.grasp_slot.shape[0] != self.model.particle_capacity:
            self._allocate_particles()

    # -- outside the captured step -------------------------------------------------------------
    def sync(self, colliders: dict, state) -> bool:
        """A new collider set (name -> Collider, in order): upload the table, carry the held
        particles of colliders that stay over to their new rows. Returns True if a device array
        was reallocated (the captured step must be captured again)."""
        if id(state) != self._state_id:  # another state (reset, restore): nothing is held
            self._state_id = id(state)
            self.grasp_slot.zero_()
        names, items = list(colliders), list(colliders.values())
        old = {n: i for i, n in enumerate(self.names)}
        slot_map = [-1] * max(1, len(self.names))
        for i, (n, c) in enumerate(zip(names, items)):
            if n in old and self.items[old[n]] is c:
                slot_map[old[n]] = i
        if self.names and slot_map != list(range(len(self.names))):
            m = self.model
            wp.launch(self.kernels.remap_grasps, dim=m.particle_capacity, device=m.device,
                      inputs=[state.topology.active, wp.array(slot_map, dtype=int, device=m.device)],
                      outputs=[self.grasp_slot])
        self.names, self.items = names, items
        self._extent = np.array([c.extent for c in items])
        self._meshes = {id(c): self._meshes[id(c)] if id(c) in getattr(self, "_meshes", {}) else self._mesh_of(c)
                        for c in items if c.shape == "mesh"}
        grown = False
        if len(items) > self.capacity:
            self._allocate_colliders(max(4, 2 * len(items)))
            grown = True
        grown |= self.table.upload({
            "kind": [SHAPES[c.shape] for c in items], "size": [c.size for c in items],
            "mesh": [self._meshes[id(c)].id if c.shape == "mesh" else 0 for c in items],
            "friction": [c.friction for c in items], "restitution": [c.restitution for c in items]})
        return grown

    def _mesh_of(self, c: Collider):
        """The Warp mesh (device BVH) of a mesh collider, kept while the collider is in the set."""
        return wp.Mesh(points=wp.array(c.vertices.astype(np.float32), dtype=wp.vec3f, device=self.model.device),
                       indices=wp.array(c.triangles.reshape(-1).astype(np.int32), dtype=wp.int32,
                                        device=self.model.device))

    def prepare(self, step: int, t0: float, dt: float, substeps: int) -> None:
        """Write the sample rows of the step after step `step` (every collider's track, twist in
        force, grasp flag and extent, and the step's start time t0 [s], length dt [s] and
        substep length) into the slot its captured `collider_motion` reads and turns into
        motion rows (the device's step counter then reads `step`, `mirror.StepMirror`)."""
        self._dt = dt
        n, h, k = len(self.items), dt / substeps, self.kernels
        view = self.sample_ring.view[int(step) % MIRROR_ROWS]
        if n:
            view[:n, :TRACK_COLUMNS] = [c.track for c in self.items]
            view[:n, k.S_TWIST] = 0.0
            view[:n, k.S_GRASP] = [c.grasp for c in self.items]
            view[:n, k.S_EXTENT] = self._extent
        for i, c in enumerate(self.items):
            c.now, c.step_dt, c.substep = t0, dt, h
            twist = c.twist_at(t0 + dt) if c.twists else None
            if twist is not None:  # (the surface velocity of a collider with a twist in force)
                s = k.S_TWIST_LIN
                view[i, k.S_TWIST], view[i, s:s + 3], view[i, s + 3:s + 6] = 1.0, *twist
        view[self.capacity, 0:3] = (t0, dt, h)
        self.sample_ring.upload(step)

    def advance(self, t1: float) -> None:
        for c in self.items:
            c.now = t1

    # -- inside the captured step --------------------------------------------------------------
    def begin_step(self, step_counter: wp.array) -> None:
        """Start of the step (inside the captured step): the sample rows of the slot the
        device's step counter names (its value before this step's row) into device memory,
        then the motion rows from them (`collider_motion`)."""
        m = self.model
        launch_per_cluster(self.kernels.collider_motion, 1, device=m.device,
                           inputs=[self.sample_ring.device_array, step_counter, self.samples, len(self.items)],
                           outputs=[self.motion, self.impulse, self.moment, self.touching, self.held])

    def run(self, solver, state, sub: int, n_sub: int) -> None:
        m, t = self.model, state.topology
        wp.launch(self.kernels.collider_contacts, dim=m.particle_capacity, device=m.device,
                  inputs=[t.active, t.particle_mass, self.table.struct, self.motion, sub / n_sub, (sub + 1) / n_sub,
                          solver.device_params.step, 1 if sub == n_sub - 1 else 0],
                  outputs=[state.particle_q, state.particle_qd, self.grasp_slot, self.grasp_local,
                           self.impulse, self.moment, self.touching, self.held])

    def end_step(self, solver, state, scale: float) -> None:
        m, t = self.model, state.topology
        if m.cluster_capacity:
            wp.launch(self.kernels.grasp_toughness, dim=m.cluster_capacity, device=m.device,
                      inputs=[t.active, t.cluster_offsets, t.member_particle, self.grasp_slot, scale],
                      outputs=[state.cluster_toughness_scale])

    def record(self, step_counter: wp.array) -> None:
        """End of the step (inside the captured step): write the step's slot of the wrench ring
        (its index from the step mirror's device counter), where the host reads it."""
        m = self.model
        host_threads.launch(self.kernels.write_wrench_rows, dim=self.capacity, device=m.device,
                            inputs=[step_counter, len(self.items), MIRROR_ROWS, self.impulse, self.moment,
                                    self.touching, self.held, self.motion],
                            outputs=[self.wrench_ring.device_array])
        self.wrench_ring.download()

    # -- feedback (host) -----------------------------------------------------------------------
    def submitted(self, step: int, time: float) -> None:
        """The step `step` (ending at simulated time `time` [s]) was launched with this collider
        set: remember what its wrench rows need to become `Wrench`es."""
        self._in_flight.append((int(step), float(time), self._dt, list(self.names), self.wrench_ring.view))

    def adopt(self, step: int) -> None:
        """The step mirror's row of `step` arrived (so did the step's wrench rows): read the
        step's slot of the ring's host view (no device access)."""
        while self._in_flight and self._in_flight[0][0] < step:  # (steps discarded unread)
            self._in_flight.popleft()
        if not self._in_flight or self._in_flight[0][0] != step:
            return
        _, time, dt, names, view = self._in_flight.popleft()
        rows = view[step % MIRROR_ROWS, :len(names)]
        if len(names) and not (rows[:, self.kernels.W_STEP] == step).all():
            raise RuntimeError(f"collider wrench rows of step {step} were overwritten before the host read them")
        k = self.kernels
        wrenches = {name: Wrench(rows[i, k.W_IMPULSE:k.W_IMPULSE + 3].copy(), rows[i, k.W_MOMENT:k.W_MOMENT + 3].copy(),
                                 rows[i, k.W_TOUCHING], rows[i, k.W_HELD], dt,
                                 rows[i, k.W_ORIENTATION:k.W_ORIENTATION + 4].copy())
                    for i, name in enumerate(names)}
        self.latest = StepWrenches(step, time, wrenches)
        self._arrived.append(self.latest)

    def take_arrived(self) -> list[StepWrenches]:
        """The steps whose wrenches arrived since the last call, oldest first (at most
        `ARRIVED_KEPT`: older ones not taken are dropped)."""
        out = list(self._arrived)
        self._arrived.clear()
        return out

    def wrenches(self) -> dict[str, Wrench]:
        """Per collider, what the body exerted on it in the newest step whose wrenches arrived
        (on the CPU the last step; on a GPU `Solver.resolve` first for the last step); never
        reads the device."""
        return self.latest.wrenches if self.latest is not None else {}
