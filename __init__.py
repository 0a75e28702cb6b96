"""Elastic Mesh Capture: a Blender extension (id ``elastic_mesh_capture``).

Once installed, this folder is the package ``bl_ext.<repository>.elastic_mesh_capture``; in the
repository's tests and tools it is loaded as ``elastic_mesh_capture``. Importing it does not
import bpy: ``core`` stays usable without Blender, and ``addon`` is imported only by
``register()``.
"""


def register():
    from . import addon

    addon.register()


def unregister():
    from . import addon

    addon.unregister()
