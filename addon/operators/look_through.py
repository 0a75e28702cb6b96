"""``emc.look_through``: view the scene through a capture camera with its own resolution.

Render resolution and pixel aspect are scene-wide in Blender, while each capture camera has
its own (stored at import); this makes a camera the scene camera and puts its values on the
scene, and switches a 3D view to that camera.
"""
from __future__ import annotations

import bpy
from bpy.props import StringProperty

from .. import cameras


class EMC_OT_look_through(bpy.types.Operator):
    """Make this capture camera the scene camera, with its own render resolution and pixel aspect, and look through it"""

    bl_idname = "emc.look_through"
    bl_label = "Look Through Capture Camera"
    bl_options = {'REGISTER', 'UNDO'}

    camera: StringProperty(name="Camera", default="",
                           description="Camera object to look through; empty for the active object")

    @classmethod
    def poll(cls, context):
        if not any(o.type == 'CAMERA' for o in context.scene.objects):
            cls.poll_message_set("The scene has no camera")
            return False
        return True

    def _target(self, context):
        if self.camera:
            return bpy.data.objects.get(self.camera)
        return context.active_object

    def execute(self, context):
        obj = self._target(context)
        if obj is None or obj.type != 'CAMERA':
            self.report({'ERROR'}, f"{self.camera or 'active object'!r} is not a camera object")
            return {'CANCELLED'}
        cameras.apply_camera_render_settings(context.scene, obj)
        space = context.space_data
        if space is not None and space.type == 'VIEW_3D':
            space.region_3d.view_perspective = 'CAMERA'
        return {'FINISHED'}


classes = (EMC_OT_look_through,)


register, unregister = bpy.utils.register_classes_factory(classes)
