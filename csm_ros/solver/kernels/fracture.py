"""Fracture detection on the device (ALGORITHM.md 9.1 with decisions 3 and 4).

A cluster is a candidate when its largest elastic principal stretch exceeds its toughness,
sigma_1 - 1 > tau_c = tau_b * scale_c * (1 + boost * exp(-falloff * t_c)), and it is not waiting
after a split (tau_b: the toughness of the cluster's body; `just_fractured`, cleared once sigma_1 - 1 <= tau_c). Evaluated by the
fracture stage's cluster pass (`topology_change.cluster_centres`); the candidate count gates
the device topology change (`fracture.FractureStage`); nothing is read back.

Profile ``reference_2016`` (`kernels/profile.py`): the criterion is |sigma_1 - 1| > tau_c (it
also fires on compression), and a candidate is tested again on the positions at the end of the
step, whose largest right singular vector is then the split normal (`topology_change.cluster_centres`).
"""

import warp as wp

from .profile import REFERENCE_2016
from .step_row import DELAY_REPEATED, STEP_DT, TOUGHNESS_BOOST, TOUGHNESS_FALLOFF, StepRow


@wp.func
def cluster_toughness(clock: float, toughness: float, scale: float, row: StepRow, profile: int):
    """tau_c of a cluster whose fracture clock reads `clock` [s], from the step row's boost and
    falloff (profile reference_2016: a boost replaces the grip multiplier `scale`, as the
    reference's S1 overwrites it)."""
    boost = row[TOUGHNESS_BOOST]
    falloff = row[TOUGHNESS_FALLOFF]
    tau = toughness * scale
    if boost > 0.0 and profile == REFERENCE_2016:
        tau = toughness
    # an infinite falloff is a boost that is gone at once (exp(-inf * 0) would be NaN)
    if boost > 0.0 and clock < 1.0e30 and falloff < 1.0e30:
        tau = tau * (1.0 + boost * wp.exp(-falloff * clock))
    return tau


@wp.func
def stretch_deviation(stretch: float, profile: int):
    """sigma_1 - 1 (profile reference_2016: |sigma_1 - 1|)."""
    if profile == REFERENCE_2016:
        return wp.abs(stretch - 1.0)
    return stretch - 1.0


@wp.func
def excess_over_toughness(
    c: int,
    stretch: float,
    toughness: float,
    scale: float,
    row: StepRow,
    profile: int,
    exhausted: int,
    cluster_fracture_clock: wp.array(dtype=float),
    cluster_just_fractured: wp.array(dtype=int),
):
    """sigma_1 - 1 - tau_c of cluster c if it is a candidate this step, else 0; advances its
    fracture clock by the step row's dt and clears its waiting flag once its stretch is back
    under its toughness (`toughness`: its body's; `scale`: its multiplier; `exhausted`: no
    room for another split, so no candidates)."""
    clock = cluster_fracture_clock[c]
    tau = cluster_toughness(clock, toughness, scale, row, profile)
    excess = stretch_deviation(stretch, profile) - tau
    waiting = cluster_just_fractured[c] != 0 and row[DELAY_REPEATED] != 0.0
    if waiting and excess <= 0.0:
        cluster_just_fractured[c] = 0
        waiting = False
    cluster_fracture_clock[c] = clock + row[STEP_DT]
    if excess > 0.0 and not waiting and exhausted == 0:
        return excess
    return 0.0
