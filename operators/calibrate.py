"""Camera calibration operators: Calibrate Camera, Cancel Calibration, Save Board Image (the
session and its checks are auto3r_addon/calibration_job.py; ``auto3r calibrate`` is the CLI twin)."""
import bpy
from bpy.props import EnumProperty, StringProperty

from ..auto3r_addon import calibration_job as CJ


def _has_settings(context) -> bool:
    return getattr(context.scene, "auto3r", None) is not None


def _workspace_status(workspace, text) -> None:
    """The status bar line while the modal calibration runs (None clears it)."""
    if workspace is not None and hasattr(workspace, "status_text_set"):
        try:
            workspace.status_text_set(text)
        except ReferenceError:   # the workspace went away (another file)
            pass


class AUTO3R_OT_calibrate_camera(bpy.types.Operator):
    """Calibrate the wrist camera: the arm moves it through views of the ChArUco board lying on the table, and
    the hand-eye fit writes the camera's mount and the board's place into the Calibration File"""

    bl_idname = "auto3r.calibrate_camera"
    bl_label = "Calibrate Camera"
    bl_options = {'REGISTER'}   # it moves an arm and writes a file: nothing to undo

    mode: EnumProperty(name="Mode", options={'SKIP_SAVE'}, default='AUTO', items=[
        ('AUTO', "Auto", "Modal with Blender responsive (the status bar shows the views); blocking in "
                         "blender --background"),
        ('BACKGROUND', "Background", "Worker thread polled by a timer; returns at once"),
        ('BLOCKING', "Blocking", "Run to the end before returning (scripts, --background)")])

    @classmethod
    def poll(cls, context):
        if not _has_settings(context):
            return False
        if CJ.current() is not None:
            cls.poll_message_set("A camera calibration is running: cancel it first")
            return False
        return True

    def _start(self, context, pump: bool):
        s = context.scene.auto3r
        if CJ.current() is not None:   # poll is skipped by some callers
            self.report({'ERROR'}, "a camera calibration is already running: cancel it first")
            return None
        try:
            return CJ.CalibrationJob(CJ.request_from_settings(s), context.scene.name).start(pump=pump)
        except CJ.CalibrationInputError as e:
            s.calibration_report = f"Error: {e}"
            self.report({'ERROR'}, str(e))
            return None

    def _end(self, job):
        if job.state == "DONE":
            self.report({'INFO'}, job.message)
            return {'FINISHED'}
        self.report({'WARNING'} if job.state == "CANCELLED" else {'ERROR'}, job.message)
        return {'CANCELLED'}

    def execute(self, context):
        blocking = self.mode == 'BLOCKING' or (self.mode == 'AUTO' and bpy.app.background)
        job = self._start(context, pump=not blocking)
        if job is None:
            return {'CANCELLED'}
        if not blocking:
            self.report({'INFO'}, f"Calibrating the camera ({job.request.source}): {job.request.views} views of the "
                                  f"board into {job.request.out}")
            return {'FINISHED'}
        try:
            job.wait()
        except KeyboardInterrupt:
            job.cancel()
            raise
        return self._end(job)

    def invoke(self, context, event):
        if self.mode != 'AUTO' or bpy.app.background or context.window is None:
            return self.execute(context)
        self._job = self._start(context, pump=True)   # the app timer keeps it going if this modal ends early
        if self._job is None:
            return {'CANCELLED'}
        wm = context.window_manager
        self._window, self._workspace = context.window, context.workspace
        self._timer = wm.event_timer_add(CJ.POLL_S, window=context.window)
        wm.modal_handler_add(self)
        _workspace_status(self._workspace, context.scene.auto3r.calibration_report)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        job = self._job
        running = job.poll()
        _workspace_status(self._workspace, job.report_line() if running else None)
        if running:
            return {'PASS_THROUGH'}
        self._remove_timer(context)
        return self._end(job)

    def cancel(self, context):
        """Blender ends the modal (another file opened): the job goes on with its timer; Cancel stops it."""
        self._remove_timer(context)
        _workspace_status(self._workspace, None)

    def _remove_timer(self, context):
        timer, self._timer = getattr(self, "_timer", None), None
        if timer is not None:
            context.window_manager.event_timer_remove(timer)


class AUTO3R_OT_cancel_calibration(bpy.types.Operator):
    """Stop the camera calibration before its next view (or during the move): the arm holds where it is and no
    file is written"""

    bl_idname = "auto3r.cancel_calibration"
    bl_label = "Cancel Calibration"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        if CJ.current() is None:
            cls.poll_message_set("No camera calibration is running")
            return False
        return True

    def execute(self, context):
        job = CJ.current()
        if job is None:
            self.report({'INFO'}, "No camera calibration is running")
            return {'CANCELLED'}
        if job.cancel(wait=3.0):
            self.report({'INFO'}, job.message)
        else:
            self.report({'WARNING'}, "Stopping the calibration: the arm finishes settling, then holds")
        return {'FINISHED'}


class AUTO3R_OT_save_board_image(bpy.types.Operator):
    """Write the printable ChArUco calibration board (PNG, A4 at 10 px/mm): print it at 100 % and lay it flat
    on the table where the object will stand"""

    bl_idname = "auto3r.save_board_image"
    bl_label = "Save Board Image"
    bl_options = {'REGISTER'}

    filepath: StringProperty(name="File Path", subtype='FILE_PATH', default="", options={'SKIP_SAVE'},
                             description="The PNG to write (empty: auto3r_board.png next to the .blend)")
    filter_glob: StringProperty(default="*.png", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        return _has_settings(context)

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.abspath(CJ.BOARD_IMAGE) if bpy.data.filepath else "auto3r_board.png"
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        try:
            path, what = CJ.save_board_image(self.filepath or CJ.BOARD_IMAGE)
        except (CJ.CalibrationInputError, OSError) as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {what} to {path}: print it at 100 % on A4 and lay it flat where the object "
                              f"will stand (Board At: roughly its centre)")
        return {'FINISHED'}


CLASSES = (AUTO3R_OT_calibrate_camera, AUTO3R_OT_cancel_calibration, AUTO3R_OT_save_board_image)
