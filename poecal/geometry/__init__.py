"""Geometry: SE(3) (``lie``), the local-POE chain (``chain``), URDF in and out (``urdf``), the robot setup
(``robot``)."""

__all__ = []
