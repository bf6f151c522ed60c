"""Auto3R core: everything that does not need Blender. Never import bpy here."""
