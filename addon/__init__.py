"""Blender side of Elastic Mesh Capture: everything that imports bpy lives under here.

``register()``/``unregister()`` are called by the package root. Each submodule that defines
Blender classes exposes its own ``register``/``unregister``; list it in ``_MODULES`` (order is
registration order; unregistration runs in reverse).
"""
from .operators import about

_MODULES = (about,)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
