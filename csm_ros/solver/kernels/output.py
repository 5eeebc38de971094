"""Per-particle output fields for publishing (run only when somebody listens)."""

import warp as wp

from .active import PARTICLES


@wp.func
def dominant_cluster_and_strain(particle_offsets: wp.array(dtype=int), particle_members: wp.array(dtype=int),
                                member_cluster: wp.array(dtype=int), member_share: wp.array(dtype=float),
                                cluster_stretch: wp.array(dtype=float), p: int):
    """Particle `p`'s dominant cluster (largest weight share; -1 if none) and strain =
    weight-blended (largest elastic principal stretch - 1) of its clusters [1]."""
    best = int(-1)
    best_share = float(-1.0)
    strain = float(0.0)
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        m = particle_members[k]
        c = member_cluster[m]
        s = member_share[m]
        strain += s * (cluster_stretch[c] - 1.0)
        if s > best_share:
            best_share = s
            best = c
    return best, strain


@wp.kernel
def particle_output_fields(
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    cluster_stretch: wp.array(dtype=float),
    # outputs
    particle_cluster: wp.array(dtype=int),
    particle_strain: wp.array(dtype=float),
):
    """Dominant cluster and strain of every particle (`dominant_cluster_and_strain`)."""
    p = wp.tid()
    best, strain = dominant_cluster_and_strain(particle_offsets, particle_members, member_cluster, member_share,
                                               cluster_stretch, p)
    particle_cluster[p] = best
    particle_strain[p] = strain


@wp.struct
class CloudPoint:
    """One published particle in the wire layout of `ros/pointcloud.POINT_DTYPE` (28 bytes):
    x, y, z float32 [m], fragment int32, cluster int32 (dominant cluster), strain float32 [1],
    rgb: the bits of the packed rgb float32 (0x00RRGGBB), held as an int32 so no float
    operation ever touches them."""

    x: wp.float32
    y: wp.float32
    z: wp.float32
    fragment: wp.int32
    cluster: wp.int32
    strain: wp.float32
    rgb: wp.int32


@wp.kernel
def pack_cloud_points(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    cluster_stretch: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    fragment: wp.array(dtype=int),
    palette: wp.array(dtype=int),
    # output
    points: wp.array(dtype=CloudPoint),
):
    """Every live particle in its published layout (one thread per particle): positions [m]
    rounded to float32, fragment, dominant cluster and strain, and the colour of its fragment
    (``palette[fragment mod len(palette)]``, as `ros/pointcloud.fragment_rgb`). Launched over
    the capacity: the live count is read here, so packing waits for no step on the host."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    best, strain = dominant_cluster_and_strain(particle_offsets, particle_members, member_cluster, member_share,
                                               cluster_stretch, p)
    q = x[p]
    f = fragment[p]
    n = palette.shape[0]
    k = f % n
    if k < 0:
        k += n
    pt = CloudPoint()
    pt.x = wp.float32(q[0])
    pt.y = wp.float32(q[1])
    pt.z = wp.float32(q[2])
    pt.fragment = f
    pt.cluster = best
    pt.strain = wp.float32(strain)
    pt.rgb = palette[k]
    points[p] = pt
