"""Shared animation core: rotations, skeletons and forward kinematics, BVH, filters, io."""
