"""volsurf: datasets of scale-normalized volume and surface area from 3D meshes."""

__version__ = "0.1.0"
