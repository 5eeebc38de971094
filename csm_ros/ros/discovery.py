"""ROS 2 discovery of the tools (`csm_view`, `csm_record`): this machine only.

They set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` before `rclpy.init`, as
``scripts/env.sh`` does for the scripts, so no DDS traffic leaves the machine.
"""

from __future__ import annotations

import os
from typing import MutableMapping

VARIABLE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
LOCALHOST = "LOCALHOST"


def keep_discovery_local(environ: MutableMapping[str, str] = os.environ) -> str | None:
    """Set `VARIABLE` to LOCALHOST in `environ` (call before `rclpy.init`). Returns the value
    it replaced when that was something else (for a log line), else None."""
    before = environ.get(VARIABLE)
    environ[VARIABLE] = LOCALHOST
    return before if before not in (None, LOCALHOST) else None
