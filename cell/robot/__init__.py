"""The robot model: description, URDF, kinematics, collision checking, IK and motion."""
