"""The skeleton, rotations and forward kinematics."""
