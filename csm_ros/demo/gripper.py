"""A scripted two-finger gripper for the bundled ``gripper`` scene (console entry ``csm_gripper``).

`finger_poses` is the script (no ROS): two box fingers on either side (z) of a point squeeze
the soft ball, open, move to the bar's free end, close on it with grasp on and pull it away
from its held end until it tears. `GripperNode` publishes it: on every /clock message (the
simulation time) it publishes each finger's PoseStamped for a little ahead (`LEAD`, so the
node interpolates between samples) and its grasp flag, and logs the wrench the fingers feel.
The script starts at the first /clock it receives (and again when the simulated time goes back:
a reset), so it may start while the simulation runs.
"""

from __future__ import annotations

import math

import numpy as np

FINGERS = ("finger_left", "finger_right")
#: Half the finger thickness along z [m] (the scene's boxes are 0.04 m thick).
FINGER_HALF = 0.02
#: Pose stamps are this far ahead of the simulation time [s].
LEAD = 0.05

#: (time [s], centre [m], half gap between the finger centres [m], grasp) keyframes; between
#: two keyframes the centre and the gap move linearly, the grasp flag is the earlier one's.
KEYFRAMES = (
    (0.0, (-0.5, 0.1, 0.0), 0.25, False),
    (0.5, (-0.5, 0.1, 0.0), 0.25, False),
    (1.5, (-0.5, 0.1, 0.0), 0.1 + FINGER_HALF - 0.05, False),  # squeeze the ball by 5 cm a side
    (2.0, (-0.5, 0.1, 0.0), 0.25, False),
    (3.0, (0.06, 0.05, 0.0), 0.25, False),
    (3.5, (0.06, 0.05, 0.0), 0.05 + FINGER_HALF - 0.015, True),  # close on the bar, grasp
    (6.5, (-0.3, 0.1, 0.0), 0.05 + FINGER_HALF - 0.015, True),  # pull it away until it tears
    (8.0, (-0.3, 0.3, 0.0), 0.05 + FINGER_HALF - 0.015, True),  # lift the torn piece
)


def finger_poses(t: float) -> tuple[dict[str, np.ndarray], bool]:
    """({finger: position [m]}, grasp) of the script at time t [s] (orientation: identity)."""
    frames = KEYFRAMES
    if t <= frames[0][0]:
        k0 = k1 = frames[0]
    elif t >= frames[-1][0]:
        k0 = k1 = frames[-1]
    else:
        i = max(j for j in range(len(frames)) if frames[j][0] <= t)
        k0, k1 = frames[i], frames[i + 1]
    a = 0.0 if k1[0] == k0[0] else (t - k0[0]) / (k1[0] - k0[0])
    centre = (1.0 - a) * np.asarray(k0[1]) + a * np.asarray(k1[1])
    gap = (1.0 - a) * k0[2] + a * k1[2]
    grasp = bool(k0[3]) and (bool(k1[3]) or a < 1.0)
    return {"finger_left": centre + (0.0, 0.0, gap), "finger_right": centre - (0.0, 0.0, gap)}, grasp


def duration() -> float:
    """Length of the script [s]."""
    return KEYFRAMES[-1][0]


def main(args=None) -> None:
    """Console entry point ``csm_gripper``: run the script against a running ``csm_node``."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Bool

    class GripperNode(Node):
        def __init__(self):
            super().__init__("csm_gripper")
            self.poses = {f: self.create_publisher(PoseStamped, f"{f}/pose", 10) for f in FINGERS}
            self.grasps = {f: self.create_publisher(Bool, f"{f}/grasp", 10) for f in FINGERS}
            self.peak = 0.0
            self.grasping = None
            self.start, self.last = None, 0.0  # simulated time the script started at, the last /clock
            self.create_subscription(Clock, "/clock", self.on_clock, 10)
            for f in FINGERS:
                self.create_subscription(WrenchStamped, f"{f}/wrench", self.on_wrench, 10)
            self.get_logger().info(f"gripper script of {duration():g} s, fingers {', '.join(FINGERS)}")

        def on_clock(self, msg: Clock) -> None:
            now = msg.clock.sec + 1e-9 * msg.clock.nanosec
            if self.start is None or now < self.last:  # first clock, or the simulation was reset
                self.start = now
                self.get_logger().info(f"script starts at simulated time {now:.3f} s")
            self.last = now
            t = now - self.start  # script time
            ahead = now + LEAD
            positions, grasp = finger_poses(t + LEAD)
            sec = int(math.floor(ahead))
            for f, p in positions.items():
                pose = PoseStamped()
                pose.header.stamp.sec, pose.header.stamp.nanosec = sec, int(round((ahead - sec) * 1e9)) % 1_000_000_000
                pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(c) for c in p)
                pose.pose.orientation.w = 1.0
                self.poses[f].publish(pose)
                self.grasps[f].publish(Bool(data=finger_poses(t)[1]))
            if grasp != self.grasping:
                self.grasping = grasp
                self.get_logger().info(f"t={t:.2f} s: grasp {'on' if grasp else 'off'}")

        def on_wrench(self, msg: WrenchStamped) -> None:
            f = msg.wrench.force
            magnitude = math.sqrt(f.x * f.x + f.y * f.y + f.z * f.z)
            if magnitude > self.peak:
                self.peak = magnitude
                if magnitude > 1.0:
                    self.get_logger().info(f"{msg.header.frame_id}: peak force {magnitude:.2f} N",
                                           throttle_duration_sec=0.5)

    from csm_ros.ros.entry import ros_only_arguments
    args = ros_only_arguments("csm_gripper", "Scripted two-finger gripper for csm_node's gripper scene.", args)
    rclpy.init(args=args)
    node = None
    try:
        node = GripperNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
