"""The Auto3R sidebar panel (View3D > Sidebar > Auto3R)."""
import bpy

from ..auto3r_addon import calibration_job, jobs
from ..auto3r_addon.settings import config_from_settings
from ..core.scan.config import QUALITY_PRESETS, ConfigError, Quality


def _fmt_seconds(s):
    if s is None:
        return "--"
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"


def _draw_target(layout, context, s):
    col = layout.column(align=True)
    col.prop(s, "target")
    if s.target is None:
        obj = context.active_object
        text = (f"Active: {obj.name}" if obj is not None and obj.type == 'MESH'
                else "Select a mesh object" if obj is None else f"{obj.name!r} is not a mesh")
        row = col.row()
        row.alert = obj is None or obj.type != 'MESH'
        row.label(text=text, icon='OBJECT_DATA')


def _draw_candidates(layout, s):
    col = layout.column(align=True)
    col.prop(s, "layout")
    col.prop(s, "candidates")
    row = col.row(align=True)
    row.prop(s, "auto_radius", text="Auto")
    sub = row.row(align=True)
    sub.enabled = not s.auto_radius
    sub.prop(s, "radius", text="Radius")
    layout.operator("auto3r.place_candidates", icon='OUTLINER_OB_CAMERA')


def _draw_robot(layout, s):
    """The Robot Arm box (Layout: Robot Arm): where the arm stands, its camera, how it moves."""
    col = layout.column(align=True)
    col.prop(s, "robot_distance")
    col.prop(s, "robot_height")
    col = layout.column(align=True)
    col.prop(s, "robot_mount")
    col.prop(s, "robot_roll")
    col.prop(s, "robot_speed")
    col = layout.column(align=True)
    col.prop(s, "travel")
    col.prop(s, "robot_budget")
    col.prop(s, "path_frames")
    row = col.row(align=True)
    row.enabled = s.path_frames > 0
    row.prop(s, "path_candidates")
    layout.prop(s, "robot_links")
    if s.robot_report:
        layout.label(text=s.robot_report, icon='INFO')
    else:
        layout.label(text="Place Candidates to find the poses the arm reaches", icon='INFO')
    _draw_calibration(layout.column(align=True), s)


def _draw_calibration(col, s):
    """The wrist camera's calibration (Calibrate Camera): the board, the views, the file, the status."""
    running = calibration_job.current() is not None
    col.label(text="Calibration", icon='CAMERA_DATA')
    sub = col.column(align=True)
    sub.enabled = not running
    sub.prop(s, "calibration_source")
    if s.calibration_source == 'REALSENSE':
        sub.prop(s, "can_port")
    sub.prop(s, "board_at")
    sub.prop(s, "calibration_views")
    sub.prop(s, "calibration_file")
    col.prop(s, "use_calibration")
    row = col.row(align=True)
    if running:
        row.operator("auto3r.cancel_calibration", icon='CANCEL')
    else:
        row.operator("auto3r.calibrate_camera", icon='PLAY')
        row.operator("auto3r.save_board_image", icon='IMAGE_DATA')
    if s.calibration_report:
        row = col.row()
        row.alert = s.calibration_report.startswith("Error")
        row.label(text=s.calibration_report, icon='ERROR' if row.alert else 'INFO')


def _auto_views_label(s) -> str:
    """What Views: Automatic comes to with these settings (ScanConfig.resolved)."""
    try:
        c = config_from_settings(s)[0].resolved()
    except (ConfigError, ValueError):
        return "Auto: fix the settings below"
    return (f"Auto: {c.views} views, chosen by {c.policy}" if c.mode.value == "active"
            else f"Auto: {c.views} well-spread views")


def _draw_scan_settings(layout, s):
    col = layout.column(align=True)
    col.prop(s, "views")
    if s.selection == 'AUTO':
        col.label(text=_auto_views_label(s), icon='INFO')
    col.prop(s, "stop_at")
    col.prop(s, "stop_gain")
    col.prop(s, "quality")
    if s.quality == 'CUSTOM':
        col.prop(s, "resolution")
        col.prop(s, "iterations")
        col.prop(s, "samples")
    else:
        p = QUALITY_PRESETS[Quality[s.quality]]
        col.label(text=f"{p.resolution} px, {p.iterations} iterations, {p.samples} samples")
    col = layout.column(align=True)
    col.prop(s, "selection")
    row = col.row()
    row.active = s.selection != 'FIXED'
    row.prop(s, "method")
    col.prop(s, "output_dir")
    col.prop(s, "overwrite")
    col = layout.column(align=True)
    col.prop(s, "eval_views")
    col.prop(s, "validation_views")
    col.prop(s, "live_every")
    col.prop(s, "seed")


def _draw_progress(layout, job):
    p = job.progress
    col = layout.column(align=True)
    col.progress(factor=job.fraction(), type='BAR',
                 text=f"Iteration {p.get('iteration', 0)} / {job.config.iterations}")
    col.label(text=f"Step {p.get('step', 0)}   Views {len(job.captured)} / {job.view_budget}")
    col.label(text=f"Elapsed {_fmt_seconds(job.elapsed())}   Remaining {_fmt_seconds(job.remaining())}")
    if p.get("psnr") is not None:
        col.label(text=f"Held-out PSNR {p['psnr']:.2f} dB")
    if p.get("predicted_psnr") is not None:
        if p.get("validation_views"):
            se = f" ± {p['predicted_psnr_se']:.2f}" if p.get("predicted_psnr_se") is not None else ""
            col.label(text=f"Estimated PSNR {p['predicted_psnr']:.2f}{se} dB (on {p['validation_views']} validation views)")
        else:
            rough = " (rough: not calibrated for this layout, size or view count)" if p.get("estimate_rough") else ""
            col.label(text=f"Predicted PSNR {p['predicted_psnr']:.2f} dB{rough}")
    if p.get("stopped"):
        col.label(text=f"Views stopped: {p['stopped']}", icon='INFO')
    if job.message:
        col.label(text=job.message)
    layout.operator("auto3r.cancel_scan", icon='CANCEL')


def _draw_legend(layout, job):
    lo, hi = job.score_range
    col = layout.column(align=True)
    col.label(text="Candidate score (per step)")
    row = col.row(align=True)
    row.label(text=f"{lo:.3g}", icon='STRIP_COLOR_05')
    row.label(text="", icon='STRIP_COLOR_09')
    row.label(text=f"{hi:.3g}", icon='STRIP_COLOR_01')
    col.label(text="Captured (numbered in order)", icon='STRIP_COLOR_04')


class AUTO3R_PT_main(bpy.types.Panel):
    bl_label = "Auto3R"
    bl_idname = "AUTO3R_PT_main"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Auto3R"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s = context.scene.auto3r
        job = jobs.current()
        settings = layout.column()
        settings.enabled = job is None
        _draw_target(settings, context, s)
        box = settings.box()
        box.label(text="Candidates", icon='CAMERA_DATA')
        _draw_candidates(box, s)
        if s.layout == 'ROBOT':
            box = settings.box()
            box.label(text="Robot Arm", icon='ARMATURE_DATA')
            _draw_robot(box, s)
        box = settings.box()
        box.label(text="Scan", icon='SETTINGS')
        _draw_scan_settings(box, s)
        box = layout.box()
        if job is not None:
            _draw_progress(box, job)
        else:
            row = box.row()
            row.scale_y = 1.5
            row.operator("auto3r.start_scan", icon='PLAY',
                         text="Start Robot Scan" if s.layout == 'ROBOT' else "Start Scan")
            if s.status:
                row = box.row()
                row.alert = s.status.startswith("Error")
                row.label(text=s.status)
            last = jobs.last_job(context.scene.name)
            if last is not None:
                for note in last.notes:
                    box.label(text=note, icon='INFO')
        shown = job or jobs.last_job(context.scene.name)
        if shown is not None and shown.progress.get("step", 0) > 0:
            _draw_legend(layout.box(), shown)
        box = layout.box()
        box.label(text="Assets", icon='EXPORT')
        col = box.column(align=True)
        col.operator("auto3r.export_gaussians", icon='EXPORT')
        col.operator("auto3r.export_captures", icon='IMAGE_DATA')
        col.operator("auto3r.import_gaussians", icon='IMPORT')
        col.operator("auto3r.clear", icon='TRASH')


CLASSES = (AUTO3R_PT_main,)
