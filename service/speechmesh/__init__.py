"""speechmesh: speech in, expressive 3D face animation out (Fan et al. 2022, joint audio-text model)."""

__version__ = "0.1.0"
