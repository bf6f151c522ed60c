"""Scan operators: Place Candidates, Start Scan, Cancel, Clear (logic in auto3r_addon/)."""
import bpy
from bpy.props import BoolProperty, EnumProperty

from ..auto3r_addon import candidates as C
from ..auto3r_addon import jobs
from ..auto3r_addon.settings import config_from_settings, links_folder
from ..auto3r_addon.target import place_candidates
from ..core.deps import require_scan_dependencies


def scan_target(context):
    """The Target of the panel, else the active object (may be None or a non-mesh)."""
    s = getattr(context.scene, "auto3r", None)
    if s is not None and s.target is not None:
        return s.target
    return context.active_object


def _poll_target(cls, context) -> bool:
    if getattr(context.scene, "auto3r", None) is None:
        return False
    obj = scan_target(context)
    if obj is None:
        cls.poll_message_set("No target: select a mesh object or set Target")
        return False
    if obj.type != 'MESH':
        cls.poll_message_set(f"{obj.name!r} is not a mesh: select a mesh object")
        return False
    return True


class AUTO3R_OT_place_candidates(bpy.types.Operator):
    """Place candidate cameras around the target (in their own collection, looking at it); with the Robot Arm
    layout, the poses the arm's wrist camera reaches, and the arm at its rest pose"""

    bl_idname = "auto3r.place_candidates"
    bl_label = "Place Candidates"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if jobs.current() is not None:
            cls.poll_message_set("A scan is running: cancel it first")
            return False
        return _poll_target(cls, context)

    def execute(self, context):
        obj = scan_target(context)
        settings = context.scene.auto3r
        try:
            config, _out = config_from_settings(settings)
            objs = place_candidates(context.scene, obj, config, links_folder(settings))
        except jobs.USER_ERRORS as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        coll = bpy.data.collections[C.COLLECTION]
        if settings.auto_radius:
            settings.radius = coll["auto3r_distance"]
        if settings.layout == 'ROBOT':
            self.report({'INFO'}, f"Placed {len(objs)} robot candidate cameras around {obj.name!r} "
                                  f"({settings.robot_report}) and the arm at its rest pose")
            views = config.resolved().views
            if len(objs) < views:
                self.report({'WARNING'}, f"the arm reaches {len(objs)} candidates, fewer than the View Budget "
                                         f"({views}): the scan takes those {len(objs)} views")
        else:
            plan = int(coll.get("auto3r_plan", 0))
            what = f" (fixed mode's {plan} views and {len(objs) - plan} more)" if plan else ""
            self.report({'INFO'}, f"Placed {len(objs)} candidate cameras{what} around {obj.name!r} "
                                  f"(radius {coll['auto3r_distance']:.3g})")
        return {'FINISHED'}


class AUTO3R_OT_start_scan(bpy.types.Operator):
    """Scan the target: capture views chosen by the method, train the Gaussians, export the asset"""

    bl_idname = "auto3r.start_scan"
    bl_label = "Start Scan"
    bl_options = {'REGISTER'}  # a running job is not undoable; Place Candidates and Clear are

    mode: EnumProperty(name="Mode", options={'SKIP_SAVE'}, default='AUTO', items=[
        ('AUTO', "Auto", "In the background with Blender responsive; blocking in blender --background"),
        ('BACKGROUND', "Background", "Worker thread; a timer renders captures and updates the scene"),
        ('BLOCKING', "Blocking", "Run to the end before returning (scripts, --background)")])

    @classmethod
    def poll(cls, context):
        if jobs.current() is not None:
            cls.poll_message_set(f"A scan of {jobs.current().target_name!r} is already running: "
                                 f"cancel it first")
            return False
        return _poll_target(cls, context)

    def execute(self, context):
        if jobs.current() is not None:  # poll is skipped by some callers
            self.report({'ERROR'}, f"a scan of {jobs.current().target_name!r} is already running; cancel it first")
            return {'CANCELLED'}
        obj = scan_target(context)
        try:
            s = context.scene.auto3r
            require_scan_dependencies()  # a clear line, not an ImportError, where torch is missing
            config, out = config_from_settings(s)
            job = jobs.start_scan(context.scene, obj, config, out, mode=self.mode.lower(), live_every=s.live_every,
                                  overwrite=s.overwrite, links_folder=links_folder(s))
        except jobs.USER_ERRORS as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        if job.running:
            arm = f" with the robot arm ({s.robot_report})" if job.setup.robot is not None else ""
            self.report({'INFO'}, f"Scanning {obj.name!r}{arm}: {job.view_budget} views with {job.config.policy}, "
                                  f"{job.config.iterations} iterations; outputs in {out}")
            return {'FINISHED'}
        for note in job.notes:
            self.report({'WARNING'}, note)
        if job.state == "ERROR":
            self.report({'ERROR'}, job.message)
            return {'CANCELLED'}
        self.report({'WARNING'} if job.state == "CANCELLED" else {'INFO'}, job.message)
        return {'FINISHED'}


class AUTO3R_OT_cancel_scan(bpy.types.Operator):
    """Stop the running scan; the views captured so far and the partial asset are kept"""

    bl_idname = "auto3r.cancel_scan"
    bl_label = "Cancel"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        if jobs.current() is None:
            cls.poll_message_set("No scan is running")
            return False
        return True

    def execute(self, context):
        job = jobs.current()
        if job.cancel(wait=2.0):
            self.report({'INFO'}, job.message or "Scan cancelled")
        else:
            self.report({'WARNING'}, "Stopping the scan: the worker is finishing its current step")
        return {'FINISHED'}


class AUTO3R_OT_clear(bpy.types.Operator):
    """Delete the candidate cameras, their markers and the robot arm (and, optionally, the scan's Gaussians)"""

    bl_idname = "auto3r.clear"
    bl_label = "Clear"
    bl_options = {'REGISTER', 'UNDO'}

    gaussians: BoolProperty(name="Gaussians Too", default=False,
                            description="Also delete the Gaussian object of the last scan")

    @classmethod
    def poll(cls, context):
        if jobs.current() is not None:
            cls.poll_message_set("A scan is running: cancel it first")
            return False
        return getattr(context.scene, "auto3r", None) is not None

    def execute(self, context):
        s = context.scene.auto3r
        n = C.clear(context.scene)
        rigs = C.clear_robot()
        s.robot_report = ""
        removed = ["the robot arm"] if rigs else []
        if self.gaussians and s.gaussians_object:
            obj = bpy.data.objects.get(s.gaussians_object)
            if obj is not None:
                C.remove_objects([obj])
                removed.append(repr(s.gaussians_object))
            s.gaussians_object = ""
        s.status = ""
        s.progress = 0.0
        if n == 0 and not removed:
            self.report({'INFO'}, "Nothing to clear")
        else:
            self.report({'INFO'}, f"Cleared {n} candidate objects" + "".join(f" and {r}" for r in removed))
        return {'FINISHED'}


CLASSES = (AUTO3R_OT_place_candidates, AUTO3R_OT_start_scan, AUTO3R_OT_cancel_scan, AUTO3R_OT_clear)
