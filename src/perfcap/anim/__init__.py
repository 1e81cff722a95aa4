"""Shared animation core: rotations, skeletons and forward kinematics, BVH, curves, filters, io."""
