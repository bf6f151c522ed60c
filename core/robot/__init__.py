"""The AgileX Piper arm with a wrist D435 (no bpy): kinematics, IK, collisions, planning, the robot
layout, trajectories and their export (see docs/robot.md)."""
