"""Arm, gripper and penetrometer: interfaces, kinematics, control, and their backends."""
