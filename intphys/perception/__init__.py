"""The perception module: a pixelNeRF-style radiance field conditioned on multi-view images."""
