"""Kinematic colliders attached to frames (`solver/contact/colliders.py`): contact, grasp, momentum exchange.

Every collider is a shape in its own frame (z is the axis of capsules and cylinders, as in
shape_msgs/SolidPrimitive) whose pose moves from the step's start pose to its end pose; a
substep sees it at the interpolated pose of its end (position linear, orientation normalised
linear interpolation), moving with the step's constant linear and angular velocity.

A particle inside a collider is moved to its surface and its velocity relative to the surface
velocity changes as at planes (`contact.contact_velocity`: restitution, friction). The push-out
direction comes from a swept test: the particle's path over the substep relative to the
collider (from ``x - h v`` in the start pose to ``x`` in the end pose) is traced (sphere tracing)
and the particle is put at the first point of it on the surface, so a collider that moves
farther than its thickness in a substep pushes particles ahead of it instead of jumping over
them; a particle already inside at the start pose is carried from its surface point there. A grasping collider (motion column `M_GRASP` non-zero) holds each particle it
touches at its position in the collider frame until the grasp is released.

The momentum every contact and hold exchanges, ``m (v_before - v_after)`` (what the body gives
the collider), and its moment about the collider frame's origin are summed per collider over the
step in float64 (world frame); the touching and the held particles of the last substep are
counted. At the end of the step (`write_wrench_rows`) every collider's row of the step's wrench
ring is written on the device (`ColliderStage.record`).
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .contact import contact_velocity
from .reductions import block_max
from .step_row import SUB_H, StepRow

COLLIDER_SPHERE = wp.constant(0)
COLLIDER_CAPSULE = wp.constant(1)
COLLIDER_BOX = wp.constant(2)
COLLIDER_CYLINDER = wp.constant(3)
COLLIDER_MESH = wp.constant(4)

#: Columns of a motion row: start position (3), start orientation xyzw (4), end position (3),
#: end orientation (4), linear velocity (3), angular velocity (3), grasp flag (1), reach (1): the
#: farthest a surface point gets from the origin plus how far any point moves in a substep [m]
#: (the broad phase: a particle farther than reach + its own substep motion cannot touch). The
#: row after the last collider holds the box (min x y z, max x y z) [m] around everything the
#: colliders sweep in the step: a particle outside it (by more than its own motion) touches none.
M_P0 = wp.constant(0)
M_Q0 = wp.constant(3)
M_P1 = wp.constant(7)
M_Q1 = wp.constant(10)
M_LIN = wp.constant(14)
M_ANG = wp.constant(17)
M_GRASP = wp.constant(20)
M_REACH = wp.constant(21)
MOTION_COLUMNS = 22

#: Columns of a sample row (float64, written by the host before each step, `ColliderStage.prepare`):
#: the collider's track (`contact.colliders.Collider.track`: stamps [s] of the segment's first and
#: second pose, then each pose's position [m] and quaternion xyzw), whether a twist is in force (1)
#: and its linear [m/s] and angular [rad/s] velocity, the grasp flag, the collider's extent [m].
#: The row after the last collider slot holds the step's start time [s], length [s] and substep
#: length [s] (columns 0, 1, 2).
(S_TA, S_TB, S_PA, S_QA, S_PB, S_QB, S_TWIST, S_TWIST_LIN, S_TWIST_ANG, S_GRASP, S_EXTENT) = (
    wp.constant(i) for i in (0, 1, 2, 5, 9, 12, 16, 17, 20, 23, 24))
SAMPLE_COLUMNS = 25

#: Columns of a wrench row (float64): step index, impulse xyz [N s], moment xyz [N m s] (world
#: frame, about the collider frame's origin), touching particles, held particles, the collider's
#: orientation xyzw at the step's end (the frame its local wrench is expressed in).
W_STEP = wp.constant(0)
W_IMPULSE = wp.constant(1)
W_MOMENT = wp.constant(4)
W_TOUCHING = wp.constant(7)
W_HELD = wp.constant(8)
W_ORIENTATION = wp.constant(9)
WRENCH_COLUMNS = 13

#: Sphere-tracing steps of the swept test and the distance [m] at which a step counts as on the surface.
SWEEP_STEPS = wp.constant(32)
SWEEP_TOLERANCE = 1.0e-6


@wp.struct
class ColliderTable:
    """Colliders: shape kind (COLLIDER_*), size [m] (sphere: (r, 0, 0); capsule: (r, half
    length between the cap centres, 0); box: half extents; cylinder: (r, half height, 0);
    mesh: unused), the Warp mesh id of a closed triangle mesh (0 for the other shapes),
    friction and restitution [1]."""

    kind: wp.array(dtype=wp.int32)
    size: wp.array(dtype=wp.vec3)
    mesh: wp.array(dtype=wp.uint64)
    friction: wp.array(dtype=float)
    restitution: wp.array(dtype=float)
    count: int


@wp.func
def collider_distance(kind: int, size: wp.vec3, mesh: wp.uint64, p: wp.vec3):
    """(signed distance [m], outward unit normal) of local point p to the collider surface (a
    mesh: to its closest point, the sign from the mesh's winding; Warp's mesh queries are single
    precision)."""
    if kind == COLLIDER_MESH:
        pf = wp.vec3f(p)
        hit = wp.mesh_query_point_sign_normal(mesh, pf, wp.float32(1.0e6))
        if not hit.result:
            return 1.0e6, wp.vec3(0.0, 0.0, 1.0)
        closest = wp.mesh_eval_position(mesh, hit.face, hit.u, hit.v)
        gap = wp.vec3(pf - closest)
        r = wp.length(gap)
        sign = float(hit.sign)
        if r > 0.0:
            return sign * r, sign * gap / r
        return 0.0, wp.vec3(wp.mesh_eval_face_normal(mesh, hit.face))
    if kind == COLLIDER_BOX:
        q = wp.vec3(wp.abs(p[0]) - size[0], wp.abs(p[1]) - size[1], wp.abs(p[2]) - size[2])
        s = wp.vec3(wp.sign(p[0]), wp.sign(p[1]), wp.sign(p[2]))
        if q[0] < 0.0 and q[1] < 0.0 and q[2] < 0.0:
            if q[0] >= q[1] and q[0] >= q[2]:
                return q[0], wp.vec3(s[0], 0.0, 0.0)
            if q[1] >= q[2]:
                return q[1], wp.vec3(0.0, s[1], 0.0)
            return q[2], wp.vec3(0.0, 0.0, s[2])
        o = wp.vec3(wp.max(q[0], 0.0) * s[0], wp.max(q[1], 0.0) * s[1], wp.max(q[2], 0.0) * s[2])
        return wp.length(o), wp.normalize(o)
    if kind == COLLIDER_CYLINDER:
        rho = wp.sqrt(p[0] * p[0] + p[1] * p[1])
        radial = wp.vec3(1.0, 0.0, 0.0)
        if rho > 0.0:
            radial = wp.vec3(p[0] / rho, p[1] / rho, 0.0)
        axial = wp.vec3(0.0, 0.0, wp.sign(p[2]))
        dr = rho - size[0]
        dz = wp.abs(p[2]) - size[1]
        if dr < 0.0 and dz < 0.0:
            if dr >= dz:
                return dr, radial
            return dz, axial
        o = wp.max(dr, 0.0) * radial + wp.max(dz, 0.0) * axial
        return wp.length(o), wp.normalize(o)
    c = wp.vec3(0.0)
    if kind == COLLIDER_CAPSULE:
        c = wp.vec3(0.0, 0.0, wp.clamp(p[2], -size[1], size[1]))
    d = p - c
    r = wp.length(d)
    n = wp.vec3(0.0, 0.0, 1.0)
    if r > 0.0:
        n = d / r
    return r - size[0], n


@wp.func
def motion_vec(motion: wp.array2d(dtype=float), k: int, col: int):
    return wp.vec3(motion[k, col], motion[k, col + 1], motion[k, col + 2])


@wp.func
def motion_quat(motion: wp.array2d(dtype=float), k: int, col: int):
    return wp.quat(motion[k, col], motion[k, col + 1], motion[k, col + 2], motion[k, col + 3])


@wp.func
def collider_pose(motion: wp.array2d(dtype=float), k: int, a: float):
    """(origin [m], orientation) of collider k at fraction a of the step."""
    c = (1.0 - a) * motion_vec(motion, k, M_P0) + a * motion_vec(motion, k, M_P1)
    q = wp.normalize((1.0 - a) * motion_quat(motion, k, M_Q0) + a * motion_quat(motion, k, M_Q1))
    return c, q


@wp.func
def staged_row(r: int, count: int, box: int):
    """Sample row of the r-th staged row: the collider rows 0..count-1, then the times row."""
    if r < count:
        return r
    return box


@wp.func
def sample_vec(samples: wp.array2d(dtype=wp.float64), k: int, col: int):
    return wp.vec3d(samples[k, col], samples[k, col + 1], samples[k, col + 2])


@wp.func
def sample_quat(samples: wp.array2d(dtype=wp.float64), k: int, col: int):
    return wp.quatd(samples[k, col], samples[k, col + 1], samples[k, col + 2], samples[k, col + 3])


@wp.func
def track_pose(samples: wp.array2d(dtype=wp.float64), k: int, t: wp.float64):
    """(position [m], unit quaternion) of collider k's track at simulated time t [s]: its first
    pose before the segment, its second after it, linear in position and normalised linear in
    orientation between them (`contact.colliders.Collider.pose_at`)."""
    ta = samples[k, S_TA]
    tb = samples[k, S_TB]
    if t >= tb:
        return sample_vec(samples, k, S_PB), sample_quat(samples, k, S_QB)
    if t <= ta:
        return sample_vec(samples, k, S_PA), sample_quat(samples, k, S_QA)
    a = (t - ta) / (tb - ta)
    one = wp.float64(1.0)
    p = (one - a) * sample_vec(samples, k, S_PA) + a * sample_vec(samples, k, S_PB)
    q = wp.normalize((one - a) * sample_quat(samples, k, S_QA) + a * sample_quat(samples, k, S_QB))
    return p, q


@wp.func
def turn_rate(q0: wp.quatd, q1: wp.quatd, dt: wp.float64):
    """Constant angular velocity [rad/s] (world frame) turning q0 into q1 (xyzw) in dt [s]."""
    w = q1[3] * q0[3] + q1[0] * q0[0] + q1[1] * q0[1] + q1[2] * q0[2]  # q1 conj(q0)
    v = wp.vec3d(-q1[3] * q0[0] + q1[0] * q0[3] - q1[1] * q0[2] + q1[2] * q0[1],
                 -q1[3] * q0[1] + q1[1] * q0[3] - q1[2] * q0[0] + q1[0] * q0[2],
                 -q1[3] * q0[2] + q1[2] * q0[3] - q1[0] * q0[1] + q1[1] * q0[0])
    if w < wp.float64(0.0):
        w = -w
        v = -v
    s = wp.length(v)
    if s < wp.float64(1.0e-15):
        return wp.vec3d(wp.float64(0.0))
    return (wp.float64(2.0) * wp.atan2(s, w) / dt / s) * v


@wp.func
def put_vec(motion: wp.array2d(dtype=float), k: int, col: int, v: wp.vec3d):
    for i in range(3):
        motion[k, col + i] = float(v[i])


@wp.kernel
def collider_motion(
    ring: wp.array3d(dtype=wp.float64),
    step_counter: wp.array(dtype=int),
    samples: wp.array2d(dtype=wp.float64),
    count: int,
    # outputs
    motion: wp.array2d(dtype=float),
    impulse: wp.array(dtype=wp.vec3d),
    moment: wp.array(dtype=wp.vec3d),
    touching: wp.array(dtype=int),
    held: wp.array(dtype=int),
):
    """Start of a step (inside the captured step; one block, `reductions.launch_per_cluster`
    with one "cluster", its lanes over the collider slots): first the host's sample rows of
    this step, slot ``step_counter[0] % slots`` of the `ring` in host memory (`step.mapped`),
    into `samples` in device memory, the lanes' loads from the host in flight at once (the
    computation's own reads are dependent: from the host each would cross the bus); then every
    collider's motion row from its sample row (start and end poses of its track at the step's
    start and end, the end orientation on the start's side, the velocities they imply or its
    twist, the grasp flag, the reach: extent (1 + spin h) + speed h), then the box row around
    what they all sweep (columns M_*; the times from the sample row after the last slot); the
    step's sums (impulse, moment, touching and held counts) start at zero for every slot."""
    _block, lane = wp.tid()
    slot = step_counter[0] % ring.shape[0]
    box = motion.shape[0] - 1
    cols = samples.shape[1]
    total = (count + 1) * cols  # (the rows in use: the colliders', then the times row `box`)
    stride = wp.block_dim()
    e = lane
    while e < total:  # (four loads from the host in flight per lane before their stores)
        v = wp.vec4d()
        for j in range(4):
            f = e + j * stride
            if f < total:
                v[j] = ring[slot, staged_row(f // cols, count, box), f % cols]
        for j in range(4):
            f = e + j * stride
            if f < total:
                samples[staged_row(f // cols, count, box), f % cols] = v[j]
        e += 4 * stride
    # (a reduction: also the barrier after which every lane reads what the others wrote)
    block_max(float(0.0))
    t0 = samples[box, 0]
    dt = samples[box, 1]
    h = samples[box, 2]
    big = float(1.0e30)
    lo = wp.vec3(big)
    hi = wp.vec3(-big)
    margin = float(0.0)
    k = lane
    while k < impulse.shape[0]:
        impulse[k] = wp.vec3d(wp.float64(0.0))
        moment[k] = wp.vec3d(wp.float64(0.0))
        touching[k] = 0
        held[k] = 0
        if k < count:
            p0, q0 = track_pose(samples, k, t0)
            p1, q1 = track_pose(samples, k, t0 + dt)
            if wp.dot(q0, q1) < wp.float64(0.0):
                q1 = -q1
            lin = (p1 - p0) / dt
            ang = turn_rate(q0, q1, dt)
            extent = samples[k, S_EXTENT]
            speed = wp.length(lin)
            reach = extent * (wp.float64(1.0) + wp.length(ang) * h) + speed * h + wp.float64(1.0e-6)
            if samples[k, S_TWIST] != wp.float64(0.0):  # the surface velocity of a twist in force
                lin = sample_vec(samples, k, S_TWIST_LIN)
                ang = sample_vec(samples, k, S_TWIST_ANG)
            put_vec(motion, k, M_P0, p0)
            put_vec(motion, k, M_P1, p1)
            for i in range(4):
                motion[k, M_Q0 + i] = float(q0[i])
                motion[k, M_Q1 + i] = float(q1[i])
            put_vec(motion, k, M_LIN, lin)
            put_vec(motion, k, M_ANG, ang)
            motion[k, M_GRASP] = float(samples[k, S_GRASP])
            motion[k, M_REACH] = float(reach)
            lo = wp.min(lo, wp.vec3(wp.min(p0, p1)))
            hi = wp.max(hi, wp.vec3(wp.max(p0, p1)))
            margin = wp.max(margin, float(extent + speed * h))
        k += wp.block_dim()
    # (every lane reaches every reduction)
    lo = -wp.vec3(block_max(-lo[0]), block_max(-lo[1]), block_max(-lo[2]))
    hi = wp.vec3(block_max(hi[0]), block_max(hi[1]), block_max(hi[2]))
    pad = wp.vec3(block_max(margin) + float(1.0e-6))
    if lane == 0 and count > 0:  # (a particle outside this box touches no collider in the step)
        lo = lo - pad
        hi = hi + pad
        for i in range(3):
            motion[box, i] = lo[i]
            motion[box, 3 + i] = hi[i]


@wp.func
def exchange(k: int, m: float, v_before: wp.vec3, v_after: wp.vec3, r: wp.vec3, touch: int,
             impulse: wp.array(dtype=wp.vec3d), moment: wp.array(dtype=wp.vec3d), touching: wp.array(dtype=int)):
    """Adds what the particle gave collider k: momentum m (v_before - v_after) at arm r."""
    j = m * (v_before - v_after)
    wp.atomic_add(impulse, k, wp.vec3d(j))
    wp.atomic_add(moment, k, wp.vec3d(wp.cross(r, j)))
    if touch != 0:
        wp.atomic_add(touching, k, 1)


@wp.kernel
def collider_contacts(
    active: wp.array(dtype=int),
    particle_mass: wp.array(dtype=float),
    colliders: ColliderTable,
    motion: wp.array2d(dtype=float),
    a0: float,
    a1: float,
    step: wp.array(dtype=StepRow),
    touch: int,
    # state (in/out)
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    grasp_slot: wp.array(dtype=int),
    grasp_local: wp.array(dtype=wp.vec3),
    # outputs (accumulated)
    impulse: wp.array(dtype=wp.vec3d),
    moment: wp.array(dtype=wp.vec3d),
    touching: wp.array(dtype=int),
    held: wp.array(dtype=int),
):
    """End of a substep (fractions a0 -> a1 of the step): held particles follow their collider,
    the others are pushed out of every collider (see the module docstring). touch: count the
    touching and the held particles (the last substep: what the step's wrench rows report);
    h from the step row."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    h = step[0][SUB_H]
    xp = x[p]
    vp = v[p]
    m = particle_mass[p]
    g = grasp_slot[p] - 1
    if g >= 0:
        if g < colliders.count and motion[g, M_GRASP] != 0.0:
            c, q = collider_pose(motion, g, a1)
            target = c + wp.quat_rotate(q, grasp_local[p])
            u = motion_vec(motion, g, M_LIN) + wp.cross(motion_vec(motion, g, M_ANG), target - c)
            exchange(g, m, vp, u, target - c, touch, impulse, moment, touching)
            if touch != 0:
                wp.atomic_add(held, g, 1)
            x[p] = target
            v[p] = u
            return
        grasp_slot[p] = 0  # released
    own = h * wp.length(vp)
    box = motion.shape[0] - 1  # the row of the box around every collider's motion in the step
    if (xp[0] < motion[box, 0] - own or xp[1] < motion[box, 1] - own or xp[2] < motion[box, 2] - own
            or xp[0] > motion[box, 3] + own or xp[1] > motion[box, 4] + own or xp[2] > motion[box, 5] + own):
        return
    for k in range(colliders.count):
        c1 = (1.0 - a1) * motion_vec(motion, k, M_P0) + a1 * motion_vec(motion, k, M_P1)
        if wp.length(xp - c1) > motion[k, M_REACH] + own:
            continue
        kind = colliders.kind[k]
        size = colliders.size[k]
        mesh = colliders.mesh[k]
        c1, q1 = collider_pose(motion, k, a1)
        local = wp.quat_rotate_inv(q1, xp - c1)
        d, nl = collider_distance(kind, size, mesh, local)
        # the particle's path over the substep relative to the collider: from where it was at
        # the substep's start (x - h v) in the start pose to where it is in the end pose
        c0, q0 = collider_pose(motion, k, a0)
        before = wp.quat_rotate_inv(q0, xp - h * vp - c0)
        d0, n0 = collider_distance(kind, size, mesh, before)
        path = local - before
        length = wp.length(path)
        if d >= 0.0 and d0 + d >= length:  # (the distance is 1-Lipschitz: no point of the path inside)
            continue
        surface = local - d * nl
        hit = int(0)
        if d0 < 0.0:  # inside already at the start: carried from its surface point there
            surface = before - d0 * n0
            hit = 1
        elif length > 0.0:  # sphere tracing to the first point of the path on the surface
            direction = path / length
            s = float(0.0)
            for _i in range(SWEEP_STEPS):
                point = before + s * direction
                dm, nm = collider_distance(kind, size, mesh, point)
                if dm <= SWEEP_TOLERANCE:
                    surface = point - dm * nm
                    hit = 1
                    break
                s = s + dm
                if s > length:
                    break
        if hit == 0 and d >= 0.0:
            continue
        ds, nl = collider_distance(kind, size, mesh, surface)
        xn = c1 + wp.quat_rotate(q1, surface)
        n = wp.quat_rotate(q1, nl)
        u = motion_vec(motion, k, M_LIN) + wp.cross(motion_vec(motion, k, M_ANG), xn - c1)
        vn = contact_velocity(vp, u, n, colliders.friction[k], colliders.restitution[k])
        if motion[k, M_GRASP] != 0.0:
            vn = u
            grasp_slot[p] = k + 1
            grasp_local[p] = surface
        exchange(k, m, vp, vn, xn - c1, touch, impulse, moment, touching)
        xp = xn
        vp = vn
        if motion[k, M_GRASP] != 0.0:
            if touch != 0:
                wp.atomic_add(held, k, 1)
            break
    x[p] = xp
    v[p] = vp


@wp.kernel
def remap_grasps(active: wp.array(dtype=int), slot_map: wp.array(dtype=int), grasp_slot: wp.array(dtype=int)):
    """After a change of the collider set: held slot s + 1 becomes slot_map[s] + 1 (-1: released)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    g = grasp_slot[p] - 1
    if g >= 0:
        grasp_slot[p] = slot_map[g] + 1


@wp.kernel
def grasp_toughness(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    grasp_slot: wp.array(dtype=int),
    scale: float,
    cluster_toughness_scale: wp.array(dtype=float),
):
    """The grip rule for grasps: a cluster with held and free members gets at least `scale`
    times its toughness (the multiplier stays until the grip rule recomputes it)."""
    c = wp.tid()
    if c >= active[CLUSTERS]:
        return
    held = int(0)
    free = int(0)
    for i in range(cluster_offsets[c], cluster_offsets[c + 1]):
        if grasp_slot[member_particle[i]] > 0:
            held = 1
        else:
            free = 1
    if held != 0 and free != 0:
        cluster_toughness_scale[c] = wp.max(cluster_toughness_scale[c], scale)


@wp.kernel
def write_wrench_rows(
    step_counter: wp.array(dtype=int),
    count: int,
    rows: int,
    impulse: wp.array(dtype=wp.vec3d),
    moment: wp.array(dtype=wp.vec3d),
    touching: wp.array(dtype=int),
    held: wp.array(dtype=int),
    motion: wp.array2d(dtype=float),
    # outputs
    ring: wp.array3d(dtype=wp.float64),
):
    """End of a step (one thread per collider slot): collider k's row of the step's slot of the
    wrench ring, ``ring[step % rows, k]`` (columns W_*); the step index is the step mirror's
    device counter, already counted for this step (`mirror.StepMirror.record`)."""
    k = wp.tid()
    if k >= count:
        return
    step = step_counter[0]
    r = step % rows
    ring[r, k, W_STEP] = wp.float64(step)
    j = impulse[k]
    a = moment[k]
    for i in range(3):
        ring[r, k, W_IMPULSE + i] = j[i]
        ring[r, k, W_MOMENT + i] = a[i]
    ring[r, k, W_TOUCHING] = wp.float64(touching[k])
    ring[r, k, W_HELD] = wp.float64(held[k])
    for i in range(4):
        ring[r, k, W_ORIENTATION + i] = wp.float64(motion[k, M_Q1 + i])
