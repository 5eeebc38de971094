"""Shared test set-up.

ROS 2 network discipline: every process the tests start (this one and the node subprocesses,
which inherit the environment) keeps DDS discovery on this machine and uses a private domain
id, chosen once per test session, so parallel sessions and other machines never see each
other. This runs at import time, before any test module imports rclpy.
"""

import os
import random

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# Property-based tests: a fresh random exploration on every local run; CI sets
# CSM_HYPOTHESIS_PROFILE=ci for the same (derandomized) examples on every run, so a landing
# never hangs on a newly drawn example. Registered before any test module builds its settings.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CSM_HYPOTHESIS_PROFILE"):
    _hypothesis_settings.load_profile(os.environ["CSM_HYPOTHESIS_PROFILE"])
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))

# CSM_CPU_BLOCKS=1 runs Warp's CPU kernels with real thread blocks (`warp.config.enable_cpu_blocks`),
# so the block-wide cluster reductions take their multi-lane path without a GPU
# (test/test_cluster_blocks.py re-runs solver tests that way).
if os.environ.get("CSM_CPU_BLOCKS") == "1":
    import warp as wp

    wp.config.enable_cpu_blocks = True
