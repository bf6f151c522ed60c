"""Auto3R for Blender: extension entry point and registration.

bpy is imported only inside register()/unregister(), so `import auto3r.core` works in plain
Python (core/ is tested without Blender). Registration lives here, above the layers: the
settings (auto3r_addon/), the operators (operators/) and the panel (panels/) each list their
classes; ``classes()`` registers them in order and unregisters them in reverse. Errors
propagate: a half-registered add-on must be visible, not silent.
"""


def classes() -> tuple:
    from .auto3r_addon import settings
    from .operators import calibrate, io, scan
    from .panels import main
    return (*settings.CLASSES, *io.CLASSES, *scan.CLASSES, *calibrate.CLASSES, *main.CLASSES)


def register():
    import bpy
    from .core import threads
    threads.configure()      # the scan's OpenMP pools must not spin beside Blender's own threads
    from .auto3r_addon import jobs, settings
    for cls in classes():
        bpy.utils.register_class(cls)
    bpy.types.Scene.auto3r = bpy.props.PointerProperty(type=settings.AUTO3R_PG_settings)
    jobs.add_handlers()


def unregister():
    import bpy
    from .auto3r_addon import calibration_job, jobs
    jobs.cancel_all()
    jobs.forget()
    calibration_job.cancel_all()
    jobs.remove_handlers()
    del bpy.types.Scene.auto3r
    for cls in reversed(classes()):
        bpy.utils.unregister_class(cls)
