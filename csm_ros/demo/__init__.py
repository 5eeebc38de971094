"""Demonstrations that drive the node from outside: `gripper` (a scripted two-finger gripper)."""
