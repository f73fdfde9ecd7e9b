"""intphys: an open implementation of 3D-IntPhys (Xue et al., CVPR 2023)."""

__version__ = "0.1.0"
