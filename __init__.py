"""Auto3R for Blender: extension entry point.

bpy is imported only inside register()/unregister(), so `import auto3r.core` works in plain
Python (core/ is tested without Blender).
"""


def register():
    from .auto3r_addon import registration
    registration.register()


def unregister():
    from .auto3r_addon import registration
    registration.unregister()
