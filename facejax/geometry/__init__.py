"""Geometry: meshes, sparse solves, rigid alignment, blendshapes, registration."""
