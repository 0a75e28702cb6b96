"""Blender side of Elastic Mesh Capture: everything that imports bpy lives under here.

``register()``/``unregister()`` are called by the package root. Each submodule that defines
Blender classes exposes its own ``register``/``unregister``; list it in ``_MODULES`` (order is
registration order: properties before the operators and panels that use them;
unregistration runs in reverse).
"""
from . import cli, panels, properties
from .operators import (about, export_cameras, import_capture, initial_mesh, look_through,
                        silhouettes, track, track_result)

_MODULES = (properties, about, import_capture, export_cameras, look_through, track_result,
            silhouettes, initial_mesh, track, panels, cli)


def register():
    done = []
    try:
        for module in _MODULES:
            module.register()
            done.append(module)
    except Exception:
        for module in reversed(done):
            module.unregister()
        raise


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
