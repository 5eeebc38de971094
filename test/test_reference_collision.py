"""The reference_2016 profile's cluster-proxy self-collision (`kernels/reference_collision.py`):
the per-cluster partner lists a particle's corrections walk."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.kernels.reference_collision import MIN_PROXY_MEMBERS
from test_fracture import pulled_bar

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_partner_lists_hold_every_proxy_pair_in_key_order(device):
    """A bar pulled apart under the reference profile, after its clusters split: every
    cluster's partner list (`proxy_partners`) is ascending and holds exactly the clusters the
    pair rules admit, computed here from the stage's own inputs (not neighbours by lineage,
    not the two halves of a split, the one of larger index with `MIN_PROXY_MEMBERS` members,
    centres closer than the summed radii; pairs within 1e-6 m of that bound may go either
    way), so walking the lists in key order visits every pair a particle was tested against
    before, in the same order."""
    sim = pulled_bar(device, 0.02, speed=2.0, **{"solver.profile": "reference_2016",
                                                 "solver.precision": "float64"})
    for _ in range(30):
        sim.step()
    stage = sim.solver.self_collisions
    t, state = sim.state.topology, sim.state
    C = sim.cluster_count
    assert C > 12, "the bar did not split"
    stride = sim.model.cluster_capacity
    partners = stage.partners.numpy().reshape(-1, stride)[:C]
    count = stage.partner_count.numpy()[:C]
    neighbours = stage.neighbours.numpy().reshape(-1, stride)[:C, :C] != 0
    sibling = state.cluster_sibling.numpy()[:C]
    offsets = t.cluster_offsets.numpy()[: C + 1]
    width = t.cluster_width.numpy()[:C].astype(np.float64)
    com = stage.com.numpy()[:C]
    members = np.diff(offsets)
    c, d = np.meshgrid(np.arange(C), np.arange(C), indexing="ij")
    dist = np.linalg.norm(com[:, None, :] - com[None, :, :], axis=2)
    reach = width[:, None] + width[None, :]
    mutual = (sibling[c] == d) & (sibling[d] == c)
    ok = (c != d) & ~neighbours & ~mutual & (members[np.maximum(c, d)] >= MIN_PROXY_MEMBERS)
    robust, border = ok & (dist < reach - 1e-6), ok & (np.abs(dist - reach) <= 1e-6)
    assert robust.sum() >= 4, "the layout has too few proxy pairs to test anything"
    for k in range(C):
        got = partners[k, : count[k]]
        assert (np.diff(got) > 0).all(), f"cluster {k}: partners not ascending"
        want = set(np.flatnonzero(robust[k]))
        may = want | set(np.flatnonzero(border[k]))
        assert want <= set(got) <= may, f"cluster {k}: {sorted(got)} against {sorted(want)}"
