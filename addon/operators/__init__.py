"""Blender operators (``emc.*``). Each module registers its own classes."""
