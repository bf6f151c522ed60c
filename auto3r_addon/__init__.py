"""Bridge between Blender (bpy) and core/."""
