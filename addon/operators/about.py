"""``emc.about``: report the extension's version and where its compiled dependencies load from.

A diagnostic for installs: SciPy and OpenCV come from the wheels bundled in the extension zip
(Blender installs them into its extensions' ``.local`` site-packages), NumPy from Blender itself.
If one of them fails to import, the operator says which and why instead of failing later in the
middle of a tracking job.
"""
from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

import bpy

#: (import name, what it is for) for the modules the core needs.
DEPENDENCIES = (("numpy", "Blender's own"), ("scipy", "bundled wheel"), ("cv2", "bundled wheel"))


def dependency_report() -> dict[str, dict[str, str]]:
    """Version and file of each dependency, or the import error.

    Returns
    -------
    dict
        ``{module: {"version": str, "file": str}}`` or ``{module: {"error": str}}``.
    """
    out = {}
    for name, _ in DEPENDENCIES:
        try:
            mod = importlib.import_module(name)
        except Exception as ex:  # noqa: BLE001 - any failure is what we want to report
            out[name] = {"error": f"{type(ex).__name__}: {ex}"}
        else:
            out[name] = {"version": str(getattr(mod, "__version__", "?")),
                         "file": str(getattr(mod, "__file__", "?"))}
    return out


def extension_version() -> str:
    """The extension's version, read from its ``blender_manifest.toml`` ("?" if unreadable)."""
    manifest = Path(__file__).resolve().parents[2] / "blender_manifest.toml"
    try:
        return str(tomllib.loads(manifest.read_text(encoding="utf-8"))["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "?"


class EMC_OT_about(bpy.types.Operator):
    """Show the Elastic Mesh Capture version and where NumPy, SciPy and OpenCV load from"""

    bl_idname = "emc.about"
    bl_label = "About Elastic Mesh Capture"
    bl_options = {'REGISTER'}

    def execute(self, context):
        deps = dependency_report()
        parts = [f"Elastic Mesh Capture {extension_version()}"]
        for name, origin in DEPENDENCIES:
            d = deps[name]
            if "error" in d:
                parts.append(f"{name}: NOT AVAILABLE ({origin}): {d['error']}")
            else:
                parts.append(f"{name} {d['version']} ({origin}) from {d['file']}")
        failed = any("error" in d for d in deps.values())
        self.report({'ERROR'} if failed else {'INFO'}, "; ".join(parts))
        return {'CANCELLED'} if failed else {'FINISHED'}


classes = (EMC_OT_about,)


register, unregister = bpy.utils.register_classes_factory(classes)
