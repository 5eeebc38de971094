"""Set-up of the node tests: every solver kernel compiled before the first of them starts a node.

The node tests wait seconds for what a node does (a message, a service answer); a node that
first compiles kernel modules (an empty Warp kernel cache: a fresh machine, a changed kernel)
can spend longer than that on its first collider or its switch to float64. The node processes
share this process's kernel cache, so building every module here once (`kernel_build`;
seconds when the cache is current, a few minutes on 2 cores when it is empty) makes their
timing independent of the cache's state.
"""

import pytest


@pytest.fixture(scope="session", autouse=True)
def solver_kernels_built():
    from csm_ros.solver.step.kernel_build import build_kernels

    build_kernels()
