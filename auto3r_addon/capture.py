"""Rendering training/evaluation views of the scan target with Cycles (Blender side).

One :class:`BlenderCapturer` configures a scene once (Cycles on the CPU, transparent film,
Standard view transform, an HDRI world, a dedicated capture camera, a depth pass written by
the compositor) and then renders a :class:`~..core.views.View` per camera with ONE render
call each: colour + alpha as a 16-bit PNG (the display-referred values a PNG render holds)
and planar depth as a 32-bit float EXR, both written by a File Output compositor node into
a private temporary folder and deleted right after reading.

Works with Blender 5.0 (``scene.compositing_node_group``, ``file_output_items``) and
Blender 4.2-4.5 (``scene.use_nodes`` / ``scene.node_tree``, ``file_slots``).
"""
from __future__ import annotations

import contextlib
import ctypes
import glob
import math
import os
from dataclasses import dataclass
from pathlib import Path
import shutil
import tempfile
import weakref

import bpy
import numpy as np

from . import compat
from ..core.cameras import Camera, focal_from_lens
from ..core.scan.config import HDRI_NAMES, ScanConfig

CAPTURE_SCENE = "Auto3R Capture"
CAMERA_NAME = "Auto3R_CaptureCam"
COMPOSITOR_NAME = "Auto3R_Capture_Compositor"
WORLD_NAME = "Auto3R_World"
BACKGROUND_DEPTH = 1e9  # Cycles' Depth pass reads 1e10 where nothing was hit (clip ranges follow the scan
                        # frame: an object of radius 1e4 sees 1e7 at most)



@dataclass
class RenderSettings:
    resolution: int = 128          # square images, pixels (the width when ``intrinsics`` is set)
    intrinsics: tuple | None = None  # (width, height, f, cx, cy) px: a real camera's (the D435's)
    samples: int = 16              # Cycles samples per pixel
    hdri: str = "courtyard"        # one of HDRI_NAMES (Blender's bundled world studio lights)
    hdri_strength: float = 1.0
    hdri_rotation_deg: float = 0.0  # rotation of the environment about world z
    lens_mm: float = 50.0
    sensor_mm: float = 36.0
    seed: int = 0
    denoise: bool = False          # OpenImageDenoise (fast prefilter): ~+0.6 s per 512 px view on 2 cores
    max_bounces: int = 4           # total light bounces (Cycles' default is 12)
    filter_width: float = 1.5      # Blackman-Harris pixel filter width in pixels (Cycles default)
    quiet: bool = True             # hide Blender's per-render log lines

    def validate(self) -> None:
        if int(self.resolution) < 8:
            raise ValueError(f"resolution must be at least 8 px, got {self.resolution}")
        if int(self.samples) < 1:
            raise ValueError(f"samples must be at least 1, got {self.samples}")
        if self.hdri not in HDRI_NAMES:
            raise ValueError(f"unknown HDRI {self.hdri!r}; choose one of {', '.join(HDRI_NAMES)}")
        if not self.lens_mm > 0 or not self.sensor_mm > 0:
            raise ValueError("lens_mm and sensor_mm must be positive")
        if not self.hdri_strength >= 0:
            raise ValueError("hdri_strength must be >= 0")


def render_settings(config: ScanConfig) -> "RenderSettings":
    """The capture settings of a (resolved) scan configuration."""
    intrinsics = None
    if config.layout.value == "robot":
        from ..core.robot.piper import d435_intrinsics
        intrinsics = d435_intrinsics(config.resolution)
    return RenderSettings(resolution=config.resolution, samples=config.samples, hdri=config.hdri, seed=config.seed,
                          intrinsics=intrinsics, denoise=config.denoise.value == "on")


def hdri_path(name: str) -> str:
    """Absolute path of one of Blender's bundled world HDRIs (``studiolights/world/NAME.exr``)."""
    if name not in HDRI_NAMES:
        raise ValueError(f"unknown HDRI {name!r}; choose one of {', '.join(HDRI_NAMES)}")
    folder = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    if folder:
        p = os.path.join(folder, name + ".exr")
        if os.path.isfile(p):
            return p
    for light in bpy.context.preferences.studio_lights:  # fallback: the studio-light registry
        if light.type == "WORLD" and os.path.splitext(light.name)[0] == name and light.path:
            return light.path
    raise ValueError(f"Blender's bundled HDRI {name}.exr was not found; reinstall Blender "
                     f"or choose another HDRI")


# --- low-level helpers ---------------------------------------------------------------------

_libc = None


@contextlib.contextmanager
def _redirect_stdout(log_path: str | None):
    """Send the process's C-level stdout (Blender's "Fra:" / "Saved:" lines) to ``log_path``."""
    global _libc
    if log_path is None:
        yield
        return
    import sys
    fd = 1  # the process's stdout, whatever sys.stdout is (pytest, the Blender UI ...)
    try:
        os.fstat(fd)
    except OSError:  # no stdout at all
        yield
        return
    if _libc is None:
        try:
            _libc = ctypes.CDLL(None)
        except OSError:
            _libc = False
    try:
        sys.stdout.flush()
    except (AttributeError, OSError, ValueError):
        pass
    if _libc:
        _libc.fflush(None)
    saved = os.dup(fd)
    try:
        with open(log_path, "ab") as log:
            os.dup2(log.fileno(), fd)
        try:
            yield
        finally:
            if _libc:
                _libc.fflush(None)
            os.dup2(saved, fd)
    finally:
        os.close(saved)


def _log_tail(path: str, n: int = 5) -> str:
    try:
        lines = Path(path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def _read_png16(path: str) -> np.ndarray:
    """RGBA PNG -> float32 (H, W, 4) in [0, 1], rows top-down."""
    try:
        import cv2
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"could not read {path}")
        scale = 65535.0 if img.dtype == np.uint16 else 255.0
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        if img.shape[2] == 3:
            img = np.concatenate([img, np.full(img.shape[:2] + (1,), scale, img.dtype)], -1)
        return img[..., [2, 1, 0, 3]].astype(np.float32) / np.float32(scale)
    except ImportError:  # pragma: no cover - opencv is a dependency; PIL reads 8 bits only
        from PIL import Image
        with Image.open(path) as im:
            return np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0


def _read_exr_channel0(path: str, width: int, height: int) -> np.ndarray:
    """First channel of a float EXR through Blender's image loader, rows top-down."""
    img = bpy.data.images.load(path, check_existing=False)
    try:
        # raw data: no conversion into the blend file's working colour space
        img.colorspace_settings.is_data = True
        w, h = img.size
        ch = img.channels
        if (w, h) != (width, height):
            raise RuntimeError(f"depth image is {w}x{h}, expected {width}x{height}")
        buf = np.empty(w * h * ch, dtype=np.float32)
        img.pixels.foreach_get(buf)
    finally:
        bpy.data.images.remove(img)
    return buf.reshape(h, w, ch)[::-1, :, 0].copy()


_LIVE_WORKDIRS: set[str] = set()   # capturers' temporary folders, for remove_temp_files


WORKDIR_PREFIX = "auto3r_capture_"


def _default_workdir() -> str:
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    _sweep_stale_workdirs(base)
    path = tempfile.mkdtemp(prefix=f"{WORKDIR_PREFIX}{os.getpid()}_", dir=base)
    _LIVE_WORKDIRS.add(path)
    try:  # so that a later process can clean up after this one if it is killed (SIGKILL)
        Path(path, "blender_tempdir").write_text(bpy.app.tempdir)
    except (OSError, AttributeError):
        pass
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


def _sweep_stale_workdirs(base: str) -> None:
    """Remove the capture folders (and Blender session folders) of killed Auto3R processes."""
    for d in glob.glob(os.path.join(base, WORKDIR_PREFIX + "*_*")):
        pid = os.path.basename(d)[len(WORKDIR_PREFIX):].split("_", 1)[0]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue
        try:
            tmp = Path(d, "blender_tempdir").read_text().strip()
        except OSError:
            tmp = ""
        _remove_blender_session(tmp)
        shutil.rmtree(d, ignore_errors=True)


def _remove_workdir(path: str) -> None:
    shutil.rmtree(path, ignore_errors=True)
    _LIVE_WORKDIRS.discard(path)


def remove_temp_files() -> None:
    """Delete every capturer's temporary folder and Blender's session folder (``blender_*``:
    Cycles' tile files, packed images). For a process that ends with ``os._exit`` or on a
    signal, which skip Blender's own clean-up; the session folder is not used again."""
    for path in list(_LIVE_WORKDIRS):
        _remove_workdir(path)
    try:
        _remove_blender_session(bpy.app.tempdir)
    except AttributeError:
        pass


def _remove_blender_session(path: str) -> None:
    """Remove a Blender session folder (``blender_*``; never anything else)."""
    if path and os.path.basename(os.path.normpath(path)).startswith("blender_"):
        shutil.rmtree(path, ignore_errors=True)


# --- the capturer --------------------------------------------------------------------------

class BlenderCapturer:
    """Renders :class:`View` s of ``scene`` with Cycles. Configures the scene once.

    It changes the scene's render settings, world, camera and compositor (use a dedicated
    scene if the user's settings must survive). bpy is not thread-safe: call it from the main
    thread only. Use one capturer per scene; call :meth:`close` (or use it as a context
    manager) to delete its temporary files and the camera and compositor it created.

    Depth is Cycles' Depth pass: the planar z of each pixel's FIRST camera sample (Cycles does
    not average it), 0 where that sample missed the object. It is exact where alpha ~ 1;
    partially covered silhouette pixels read either a nearby surface z or 0.
    """

    def __init__(self, scene=None, settings: RenderSettings | None = None, workdir=None):
        self.scene = scene if scene is not None else bpy.context.scene
        self.settings = settings if settings is not None else RenderSettings()
        self.settings.validate()
        self._own_workdir = workdir is None
        if workdir is None:
            self.workdir = _default_workdir()
        else:
            self.workdir = os.path.abspath(os.fspath(workdir))
            os.makedirs(self.workdir, exist_ok=True)
        self._outdir = os.path.join(self.workdir, "frame")
        os.makedirs(self._outdir, exist_ok=True)
        self._log = os.path.join(self.workdir, "blender.log") if self.settings.quiet else None
        if self._own_workdir:
            self._finalizer = weakref.finalize(self, _remove_workdir, self.workdir)
        else:
            self._finalizer = None
        self.n_captures = 0
        self._configure()

    # --- set-up ----------------------------------------------------------------------------
    def _configure(self) -> None:
        s, st = self.scene, self.settings
        r = s.render
        r.engine = "CYCLES"
        cy = s.cycles
        cy.device = "CPU"
        cy.samples = int(st.samples)
        cy.use_adaptive_sampling = False
        cy.seed = int(st.seed)
        cy.use_animated_seed = False
        cy.max_bounces = int(st.max_bounces)
        for attr in ("diffuse_bounces", "glossy_bounces", "transmission_bounces"):
            setattr(cy, attr, min(getattr(cy, attr), int(st.max_bounces)))
        # pinned, not left to the scene: a new scene's AUTOMATIC pattern differs from the factory
        # scene's, and captures must not depend on the scene they are rendered in
        try:
            cy.sampling_pattern = "TABULATED_SOBOL"
        except (TypeError, AttributeError):  # a Cycles without it: its only pattern
            pass
        cy.pixel_filter_type = "BLACKMAN_HARRIS"
        cy.filter_width = float(st.filter_width)
        cy.use_denoising = bool(st.denoise)
        if st.denoise:
            cy.denoiser = "OPENIMAGEDENOISE"
            # the albedo and normal guides denoised with the colour, not first on their own: a 1024 px
            # capture at 16 samples 9.6 s instead of 20.7, within 49.9 dB of a 64-sample render (47.7 at
            # 512 px; ACCURATE 52.7 / 49.9): far above any asset's error (docs/results.md, presets)
            cy.denoising_prefilter = "FAST"
        if hasattr(cy, "use_light_tree"):
            cy.use_light_tree = True
        r.film_transparent = True
        r.resolution_x = r.resolution_y = int(st.resolution)
        r.resolution_percentage = 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.use_border = False
        r.dither_intensity = 0.0
        r.use_persistent_data = True  # keep Cycles' scene (BVH, HDRI) between camera moves
        r.use_compositing = True
        if hasattr(r, "use_sequencer"):
            r.use_sequencer = False
        r.use_file_extension = True
        # display-referred colour exactly as a PNG render with the Standard view transform
        s.display_settings.display_device = "sRGB"
        vs = s.view_settings
        vs.view_transform = "Standard"
        vs.look = "None"
        vs.exposure = 0.0
        vs.gamma = 1.0
        vs.use_curve_mapping = False
        if hasattr(vs, "use_white_balance"):
            vs.use_white_balance = False
        if s.frame_current != s.frame_start:
            s.frame_current = s.frame_start
        self._setup_world()
        self._setup_camera()
        self.view_layer = s.view_layers[0] if len(s.view_layers) else bpy.context.view_layer
        for vl in s.view_layers:
            vl.use = vl == self.view_layer
        self.view_layer.use_pass_z = True
        self.view_layer.use_pass_combined = True
        self._setup_compositor()

    def _setup_world(self) -> None:
        st = self.settings
        world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
        compat.enable_world_nodes(world)
        nt = world.node_tree
        nt.nodes.clear()
        out = nt.nodes.new("ShaderNodeOutputWorld")
        bg = nt.nodes.new("ShaderNodeBackground")
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        mapping = nt.nodes.new("ShaderNodeMapping")
        texco = nt.nodes.new("ShaderNodeTexCoord")
        env.image = bpy.data.images.load(hdri_path(st.hdri), check_existing=True)
        mapping.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(st.hdri_rotation_deg))
        bg.inputs["Strength"].default_value = float(st.hdri_strength)
        nt.links.new(texco.outputs["Generated"], mapping.inputs["Vector"])
        nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
        # Cycles' automatic importance map is 4096 wide for the 1024-wide bundled HDRIs and costs
        # 3-4 s before the first render of every scan; twice the image's width (2048 here) takes
        # ~1 s and renders with the same noise (bench: PSNR against a 1024-sample render within
        # 0.01 dB at 32 samples; 1024 wide loses 0.1 dB)
        cw = getattr(world, "cycles", None)
        if cw is not None and hasattr(cw, "sample_map_resolution"):
            cw.sampling_method = "MANUAL"
            cw.sample_map_resolution = int(min(4096, max(256, 2 * env.image.size[0])))
        self.scene.world = world
        self.world = world

    def _setup_camera(self) -> None:
        st = self.settings
        obj = bpy.data.objects.get(CAMERA_NAME)
        if obj is None or obj.type != "CAMERA":
            data = bpy.data.cameras.new(CAMERA_NAME)
            obj = bpy.data.objects.new(CAMERA_NAME, data)
        if obj.name not in self.scene.collection.objects:
            self.scene.collection.objects.link(obj)
        cam = obj.data
        cam.type = "PERSP"
        cam.lens_unit = "MILLIMETERS"
        cam.sensor_fit = "AUTO"
        cam.sensor_width = float(st.sensor_mm)
        cam.lens = float(st.lens_mm)
        cam.shift_x = cam.shift_y = 0.0
        if hasattr(cam, "dof"):
            cam.dof.use_dof = False
        obj.parent = None
        for con in list(obj.constraints):
            obj.constraints.remove(con)
        self.scene.camera = obj
        self.camera_object = obj

    def _setup_compositor(self) -> None:
        s = self.scene
        compat.use_cpu_compositor(s)
        if compat.COMPOSITOR_NODE_GROUP:
            ng = bpy.data.node_groups.get(COMPOSITOR_NAME)
            if ng is None or ng.bl_idname != "CompositorNodeTree":
                ng = bpy.data.node_groups.new(COMPOSITOR_NAME, "CompositorNodeTree")
            ng.nodes.clear()
            compat.set_scene_compositor(s, ng)
            rl = ng.nodes.new("CompositorNodeRLayers")
            rl.scene = s
            rl.layer = self.view_layer.name
            fo = ng.nodes.new("CompositorNodeOutputFile")
            fo.directory = self._outdir + os.sep
            fo.file_name = ""
            fo.format.media_type = "IMAGE"       # before file_format, else only multilayer EXR
            fo.format.file_format = "OPEN_EXR"
            fo.format.color_depth = "32"
            fo.format.exr_codec = "NONE"
            fo.file_output_items.clear()
            fo.file_output_items.new("FLOAT", "depth")
            rgba = fo.file_output_items.new("RGBA", "rgba")
            rgba.override_node_format = True
            f = rgba.format
            f.media_type = "IMAGE"
            f.file_format = "PNG"
            f.color_mode = "RGBA"
            f.color_depth = "16"
            f.compression = 0
            rgba.save_as_render = True
            fo.save_as_render = True
            ng.links.new(rl.outputs["Depth"], fo.inputs["depth"])
            ng.links.new(rl.outputs["Image"], fo.inputs["rgba"])
            # The group output is what Blender shows as the render result.
            if not any(it.item_type == "SOCKET" and it.in_out == "OUTPUT" for it in ng.interface.items_tree):
                ng.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
            go = ng.nodes.new("NodeGroupOutput")
            ng.links.new(rl.outputs["Image"], go.inputs[0])
            self.compositor = ng
        else:  # Blender 4.2 - 4.5
            s.use_nodes = True
            tree = s.node_tree
            tree.nodes.clear()
            rl = tree.nodes.new("CompositorNodeRLayers")
            rl.scene = s
            rl.layer = self.view_layer.name
            comp = tree.nodes.new("CompositorNodeComposite")
            tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
            fo = tree.nodes.new("CompositorNodeOutputFile")
            fo.base_path = self._outdir + os.sep
            fo.format.file_format = "OPEN_EXR"
            fo.format.color_depth = "32"
            fo.format.exr_codec = "NONE"
            fo.file_slots.clear()
            fo.file_slots.new("depth")
            fo.file_slots.new("rgba")
            depth_slot, rgba_slot = fo.file_slots["depth"], fo.file_slots["rgba"]
            depth_slot.path = "depth"
            depth_slot.use_node_format = True
            rgba_slot.path = "rgba"
            rgba_slot.use_node_format = False
            f = rgba_slot.format
            f.file_format = "PNG"
            f.color_mode = "RGBA"
            f.color_depth = "16"
            f.compression = 0
            if hasattr(rgba_slot, "save_as_render"):
                rgba_slot.save_as_render = True
            if hasattr(fo, "save_as_render"):
                fo.save_as_render = True
            tree.links.new(rl.outputs["Depth"], fo.inputs["depth"])
            tree.links.new(rl.outputs["Image"], fo.inputs["rgba"])
            self.compositor = tree

    # --- cameras ---------------------------------------------------------------------------
    def camera(self, c2w_opencv: np.ndarray) -> Camera:
        """A :class:`Camera` with this capturer's resolution and lens at pose ``c2w_opencv``."""
        st = self.settings
        if st.intrinsics is not None:
            w, h, f, cx, cy = st.intrinsics
            return Camera(int(w), int(h), float(f), float(f), float(cx), float(cy),
                          np.asarray(c2w_opencv, dtype=np.float64))
        n = int(st.resolution)
        fx, fy = focal_from_lens(st.lens_mm, st.sensor_mm, st.sensor_mm, "AUTO", n, n)
        return Camera(n, n, fx, fy, n / 2, n / 2, np.asarray(c2w_opencv, dtype=np.float64))

    def _apply_camera(self, camera: Camera) -> None:
        w, h = int(camera.width), int(camera.height)
        s = max(w, h)
        if not math.isclose(camera.fx, camera.fy, rel_tol=1e-6):
            raise ValueError(f"Blender cameras have square pixels: fx ({camera.fx}) != fy ({camera.fy})")
        if not (camera.fx > 0):
            raise ValueError(f"focal length must be positive, got {camera.fx}")
        shift_x = (w / 2 - camera.cx) / s
        shift_y = (camera.cy - h / 2) / s
        if abs(shift_x) > 1e-9 or abs(shift_y) > 1e-9:
            # Supported by Blender's lens shift (Camera.from_blender semantics) but unusual.
            if abs(shift_x) > 0.5 or abs(shift_y) > 0.5:
                raise ValueError(f"principal point ({camera.cx}, {camera.cy}) is outside the "
                                 f"{w}x{h} image; use a centred camera")
        r = self.scene.render
        if r.resolution_x != w or r.resolution_y != h:
            r.resolution_x, r.resolution_y = w, h
        cam = self.camera_object.data
        cam.sensor_fit = "AUTO"
        cam.sensor_width = float(self.settings.sensor_mm)
        cam.lens = float(camera.fx) * cam.sensor_width / s
        cam.shift_x, cam.shift_y = shift_x, shift_y
        cam.clip_start = float(camera.near)
        cam.clip_end = float(camera.far)
        from mathutils import Matrix
        self.camera_object.matrix_world = Matrix(camera.blender_matrix_world().tolist())
        self.scene.camera = self.camera_object

    # --- rendering -------------------------------------------------------------------------
    def _clear_outdir(self) -> None:
        for p in glob.glob(os.path.join(self._outdir, "*")):
            try:
                os.unlink(p)
            except IsADirectoryError:
                shutil.rmtree(p, ignore_errors=True)
            except FileNotFoundError:
                pass

    def _find(self, prefix: str, ext: str) -> str:
        hits = sorted(glob.glob(os.path.join(self._outdir, f"{prefix}*{ext}")))
        if not hits:
            tail = _log_tail(self._log) if self._log else ""
            raise RuntimeError(f"Blender wrote no {prefix}{ext} render output in {self._outdir}"
                               + (f" (log: {tail})" if tail else ""))
        return hits[-1]

    def render_arrays(self, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render ``camera`` once: (rgb (H,W,3), alpha (H,W), depth (H,W)) float32 arrays."""
        if compat.COMPOSITOR_NODE_GROUP and compat.scene_compositor(self.scene) != self.compositor:
            compat.set_scene_compositor(self.scene, self.compositor)  # someone swapped it out
        self._apply_camera(camera)
        self._clear_outdir()
        try:
            try:
                with _redirect_stdout(self._log):
                    bpy.ops.render.render(write_still=False, scene=self.scene.name)
            except RuntimeError as e:
                tail = _log_tail(self._log) if self._log else ""
                raise RuntimeError(f"Cycles render failed: {str(e).strip()}"
                                   + (f" (log: {tail})" if tail else "")) from None
            rgba = _read_png16(self._find("rgba", ".png"))
            depth = _read_exr_channel0(self._find("depth", ".exr"), camera.width, camera.height)
        finally:
            self._clear_outdir()
            if self._log and os.path.exists(self._log) and os.path.getsize(self._log) > 1 << 20:
                os.unlink(self._log)
        if rgba.shape[:2] != (camera.height, camera.width):
            raise RuntimeError(f"render is {rgba.shape[1]}x{rgba.shape[0]}, expected "
                               f"{camera.width}x{camera.height}")
        far = min(BACKGROUND_DEPTH, 2.0 * camera.far)  # nothing is hit beyond the clip range
        depth = np.where(np.isfinite(depth) & (depth < far) & (depth > 0), depth, 0.0)
        self.n_captures += 1
        return (np.ascontiguousarray(rgba[..., :3]), np.ascontiguousarray(rgba[..., 3]),
                depth.astype(np.float32))

    def capture(self, camera: Camera, name: str = ""):
        """Render one :class:`~..core.views.View` (straight sRGB rgb, alpha, planar depth)."""
        from ..core.assets.captures import View
        rgb, alpha, depth = self.render_arrays(camera)
        return View(camera, rgb, alpha, depth, name)

    # --- clean-up --------------------------------------------------------------------------
    def close(self) -> None:
        """Delete the temporary folder (if this capturer made it) and its datablocks."""
        try:
            obj = self.camera_object
            data = obj.data
            bpy.data.objects.remove(obj, do_unlink=True)
            if data.users == 0:
                bpy.data.cameras.remove(data)
        except (ReferenceError, AttributeError):
            pass
        try:
            if compat.COMPOSITOR_NODE_GROUP and isinstance(self.compositor, bpy.types.NodeTree):
                if compat.scene_compositor(self.scene) == self.compositor:
                    compat.set_scene_compositor(self.scene, None)
                bpy.data.node_groups.remove(self.compositor)
        except (ReferenceError, AttributeError):
            pass
        self.compositor = None
        if self._finalizer is not None:
            self._finalizer()
        else:
            shutil.rmtree(self._outdir, ignore_errors=True)
            if self._log and os.path.exists(self._log):
                os.unlink(self._log)

    def __enter__(self) -> "BlenderCapturer":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


class CaptureStage:
    """Captures of one target in a private scene (``Auto3R Capture``) that links it, so the
    artist's scene keeps its render settings, world, camera and compositor. Main thread only;
    datablocks are looked up by name, never held across timer ticks (undo replaces them)."""

    def __init__(self, obj, settings: RenderSettings):
        old = bpy.data.scenes.get(CAPTURE_SCENE)
        if old is not None:
            bpy.data.scenes.remove(old)
        cs = bpy.data.scenes.new(CAPTURE_SCENE)
        self.scene_name = cs.name
        self.settings = settings
        try:
            cs.collection.objects.link(obj)
            self.capturer = BlenderCapturer(cs, settings)
        except (RuntimeError, ValueError) as e:
            self.capturer = None
            self.close()
            raise RuntimeError(f"could not set up the capture scene: {e}") from None

    @property
    def alive(self) -> bool:
        return self.capturer is not None and bpy.data.scenes.get(self.scene_name) is not None

    def camera(self, c2w_opencv) -> Camera:
        return self.capturer.camera(c2w_opencv)

    def capture(self, camera: Camera, name: str):
        return self.capturer.capture(camera, name)

    def forget(self) -> None:
        """After an undo: drop every datablock reference without using it (they are stale)."""
        if self.capturer is not None:
            self.capturer.__dict__.update(scene=None, camera_object=None, world=None, compositor=None)
            self.capturer = None

    def close(self) -> None:
        """Remove the capture scene, its camera, compositor and temporary files."""
        cs = bpy.data.scenes.get(self.scene_name)
        if cs is not None:
            # turning persistent data off frees the Cycles session kept between captures, so no
            # render engine outlives the scene (and its pointers into it)
            cs.render.use_persistent_data = False
        cap, self.capturer = self.capturer, None
        if cap is not None:
            try:
                cap.close()
            except Exception:  # noqa: BLE001 - clean-up must go on
                import traceback
                traceback.print_exc()
        cs = bpy.data.scenes.get(self.scene_name)
        if cs is not None:
            bpy.data.scenes.remove(cs)
        world = bpy.data.worlds.get(WORLD_NAME)
        if world is not None and world.users == 0:
            bpy.data.worlds.remove(world)

    def __enter__(self) -> "CaptureStage":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False
