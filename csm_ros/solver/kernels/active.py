"""Live row counts of the device buffers, read by the kernels of the step.

Buffers hold head-room past the live rows (`Model` capacities). The kernels of a step launch
over the capacities and return at once for a row past the live count, read on the device from
``active`` = [particles, clusters, memberships] (`state.topology.active`, int [3]). A fracture changes the counts by
writing that array, so a captured step stays valid across topology changes; it is captured
again only when a buffer is reallocated.
"""

import warp as wp

#: Index of the live particle count in ``active``.
PARTICLES = wp.constant(0)
#: Index of the live cluster count in ``active``.
CLUSTERS = wp.constant(1)
#: Index of the live membership count in ``active``.
MEMBERS = wp.constant(2)
#: Length of ``active``.
ACTIVE_SLOTS = 3
