"""Solver profiles: which variant of a step the kernels follow (``solver.profile``).

``csm`` is this project's step (ALGORITHM.md section 17 decisions); ``reference_2016`` follows
the 2016 reference code's step literally where the two differ, so that its published runs can
be reproduced (docs/PROFILES.md lists every difference). Kernels take the code as an ``int``
argument and branch on it; the stage order is chosen in `solver.Solver` from the same code.
"""

import warp as wp

CSM = wp.constant(0)
REFERENCE_2016 = wp.constant(1)

#: ``solver.profile`` value -> the code passed to kernels.
PROFILE_CODES = {"csm": 0, "reference_2016": 1}


def profile_code(params) -> int:
    """The kernel code of `params.solver_profile`."""
    return PROFILE_CODES[params.solver_profile]
