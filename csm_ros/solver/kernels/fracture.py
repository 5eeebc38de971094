"""Fracture detection on the device (ALGORITHM.md 9.1 with decisions 3 and 4).

A cluster is a candidate when its largest elastic principal stretch exceeds its toughness,
sigma_1 - 1 > tau_c = tau_b * scale_c * (1 + boost * exp(-falloff * t_c)), and it is not waiting
after a split (tau_b: the toughness of the cluster's body; `just_fractured`, cleared once sigma_1 - 1 <= tau_c). The candidate count
gates the device topology change (`fracture.FractureStage`); nothing is read back.
"""

import warp as wp

from ..materials import TOUGHNESS, MaterialRow
from .active import CLUSTERS


@wp.kernel
def detect_fracture(
    active: wp.array(dtype=int),
    cluster_stretch: wp.array(dtype=float),
    cluster_toughness_scale: wp.array(dtype=float),
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    boost: float,
    falloff: float,
    dt: float,
    delay_repeated: int,
    exhausted: int,
    # state (in/out)
    cluster_fracture_clock: wp.array(dtype=float),
    cluster_just_fractured: wp.array(dtype=int),
    # outputs
    cluster_excess: wp.array(dtype=float),
    candidate_count: wp.array(dtype=int),
):
    c = wp.tid()
    if c >= active[CLUSTERS]:
        return
    clock = cluster_fracture_clock[c]
    tau = material[cluster_body[c]][TOUGHNESS] * cluster_toughness_scale[c]
    if boost > 0.0 and clock < 1.0e30:
        tau = tau * (1.0 + boost * wp.exp(-falloff * clock))
    excess = cluster_stretch[c] - 1.0 - tau
    waiting = cluster_just_fractured[c] != 0 and delay_repeated != 0
    if waiting and excess <= 0.0:
        cluster_just_fractured[c] = 0
        waiting = False
    if excess > 0.0 and not waiting and exhausted == 0:
        cluster_excess[c] = excess
        wp.atomic_add(candidate_count, 0, 1)
    else:
        cluster_excess[c] = 0.0
    cluster_fracture_clock[c] = clock + dt
