"""The bpy-free core of Elastic Mesh Capture.

Depends on numpy, scipy and opencv-python-headless only, and never imports bpy. Geometry is
passed as plain arrays: vertices ``V`` (n, 3) float64, faces ``F`` (m, 3) int32. See
``core/capture.py`` for the coordinate conventions used throughout.
"""
