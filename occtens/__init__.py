"""OccTENS: 3D occupancy world model via temporal next-scale prediction."""

__version__ = "0.1.0"
