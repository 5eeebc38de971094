"""Per-particle output fields for publishing (run only when somebody listens)."""

import warp as wp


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
    """Dominant cluster (largest weight share; -1 if none) and strain = weight-blended
    (largest elastic principal stretch - 1) of the particle's clusters [1]."""
    p = wp.tid()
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
    particle_cluster[p] = best
    particle_strain[p] = strain
