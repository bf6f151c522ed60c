"""The D435's digital twin (no bpy): an ``rs.software_device`` that streams what a render
callback draws, through pyrealsense2's own frames, so :class:`~.camera.RealSenseCamera` reads it
exactly as it reads the real camera, and records it to a file that plays back bit for bit.

Only the hardware is simulated. The device has a colour sensor (RGB8, with the D435 colour
camera's exposure, gain and white-balance controls, so a camera's exposure lock runs on it too)
and a depth sensor (Z16, depth units 0.001 m: a read-only ``depth_units`` option makes it a
depth sensor with a depth scale). Both streams share one set of intrinsics (the D435 colour
stream's by default, from :func:`~.piper.d435_intrinsics`) and an identity extrinsic: the twin's
depth is rendered from the colour camera, i.e. already aligned to colour, as ``rs.align``
delivers it from a real D435 (whose depth imager has its own intrinsics, 15 mm to the side).

``render() -> (rgb, depth_m)``: rgb (H, W, 3) uint8, depth (H, W) planar z in metres, 0 where
nothing is hit. In the product it is a Cycles render from the pose the simulated arm reports.

Depth is made D435-like unless ``noise=False``: Gaussian error with RMS growing with the square
of the distance, sigma_z = z^2 * subpixel / (f * baseline) (stereo disparity error ``subpixel``
= 0.08 px, baseline 50 mm, ``f`` the stereo imagers' focal length in pixels: 383 px at 640 px
wide, the D435 depth stream's; scaled with the width), plus random dropouts (fraction
``dropout``). Always: holes (0) closer than ``min_depth_m`` (0.2 m, the D435's minimum range) and
beyond Z16's 65.535 m, quantised to the 1 mm depth unit. Seeded by ``seed``.

How frames flow, in pyrealsense2 2.59 (all checked):
- ``software_sensor.on_video_frame`` hands a frame (its pixels copied) to the callback the sensor
  was started with. :class:`~.camera.RealSenseCamera` opens both sensors on the twin's profiles,
  starts them into one bounded queue each and pairs colour and depth by frame number and
  timestamp. Not ``rs.syncer``: it drops the very first frame pushed to it. Not
  ``software_device.add_to(context)`` + ``rs.pipeline``: 2.59 keeps only a weak reference to the
  device's info there, so the context never lists the twin ("No device connected").
- Recording: ``rs.recorder(path, software_device)`` wraps the device; streaming from the
  *recorder's* sensors (same profiles) writes every pushed frame to ``path`` with its frame
  number, timestamp, intrinsics, extrinsics and depth units; the file is finished when the
  recorder is destroyed. 2.59 writes ROS2 ``.db3`` only (any other name: "Output file must have
  .db3 extension"). ``rs.config.enable_device_from_file`` + ``rs.pipeline`` plays it (its syncer,
  not in real time, may drop the first frame); :meth:`~.camera.RealSenseCamera.open_bag` plays it
  from the same playback device's sensors, every frame, bit for bit.
- ``rs.option_range(min, max, step, default)`` swaps step and default in 2.59's binding: the
  colour options' ranges are set by attribute.

Timestamps: a frame's time is ``clock()`` seconds (inject any callable), in whole microseconds,
read just before the render callback, i.e. when the scene is posed; by default a synthetic clock,
frame_number / fps, so recordings are deterministic. ``clock=time.time`` stamps frames on the
host's clock (``system_time`` domain), as a D435's global time is, which a moving arm's feedback
maps to.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .camera import CameraError, Intrinsics, _rs
from .piper import d435_intrinsics

DEPTH_UNITS_M = 0.001        # metres per Z16 unit (the D435's default)
BASELINE_M = 0.050           # D435 stereo baseline
SUBPIXEL_PX = 0.08           # stereo matching's disparity RMS error
STEREO_FOCAL_PX_640 = 383.0  # the D435 depth stream's focal length at 640 px wide
MIN_DEPTH_M = 0.2            # the D435's minimum range (roughly)
DROPOUT = 0.002              # fraction of pixels with no depth, at random
# the D435 colour sensor's exposure controls (registers only: the render is not re-exposed);
# exposure counts 100 us steps. (option, min, max, step, default)
COLOR_OPTIONS = (("enable_auto_exposure", 0, 1, 1, 1), ("exposure", 1, 10000, 1, 156), ("gain", 0, 128, 1, 64),
                 ("enable_auto_white_balance", 0, 1, 1, 1), ("white_balance", 2800, 6500, 10, 4600))


def _intrinsics(intrinsics: Intrinsics | None, width: int) -> Intrinsics:
    if intrinsics is not None:
        return intrinsics
    w, h, f, cx, cy = d435_intrinsics(width)
    return Intrinsics(w, h, f, f, cx, cy)


class CameraTwin:
    """A D435 stand-in fed on demand by ``render`` (see the module notes). ``push()`` renders and
    streams one pair; ``unplug()`` simulates a dead USB link (pushes nothing until ``plug()``)."""

    def __init__(self, render: Callable[[], tuple[np.ndarray, np.ndarray]], width: int = 640,
                 intrinsics: Intrinsics | None = None, fps: int = 30, noise: bool = True, seed: int = 0,
                 dropout: float = DROPOUT, min_depth_m: float = MIN_DEPTH_M,
                 stereo_focal_px: float | None = None, clock: Callable[[], float] | None = None):
        self.render, self.fps, self.noise, self.dropout = render, int(fps), bool(noise), float(dropout)
        self.intrinsics = _intrinsics(intrinsics, width)
        self.min_depth_m = float(min_depth_m)
        self.stereo_focal_px = float(stereo_focal_px if stereo_focal_px is not None
                                     else STEREO_FOCAL_PX_640 * self.intrinsics.width / 640)
        self.clock, self.rng = clock, np.random.default_rng(seed)
        self.frame_number, self.connected = 0, True
        self._build(_rs())

    def _build(self, rs) -> None:
        i = self.intrinsics
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = i.width, i.height, i.fx, i.fy, i.cx, i.cy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, "Auto3R D435 twin")
        self.device.register_info(rs.camera_info.serial_number, "twin")
        self.color_sensor = self.device.add_sensor("RGB Camera")
        self.depth_sensor = self.device.add_sensor("Stereo Module")
        self.color_profile = self.color_sensor.add_video_stream(
            self._stream(rs, rs.stream.color, rs.format.rgb8, 3, 0, intr)).as_video_stream_profile()
        self.depth_profile = self.depth_sensor.add_video_stream(
            self._stream(rs, rs.stream.depth, rs.format.z16, 2, 1, intr)).as_video_stream_profile()
        self.depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
        for option, lo, hi, step, default in COLOR_OPTIONS:
            r = rs.option_range()   # by attribute (see the module notes)
            r.min, r.max, r.step, r.default = lo, hi, step, default
            self.color_sensor.add_option(getattr(rs.option, option), r, True)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(self.color_profile, identity)
        # clock=time.time: the host's own clock, as a D435's global time maps to it (system_time)
        self._domain = rs.timestamp_domain.system_time if self.clock is time.time else rs.timestamp_domain.hardware_clock
        self._software_frame = rs.software_video_frame

    def _stream(self, rs, kind, fmt, bpp: int, uid: int, intr):
        s = rs.video_stream()
        s.type, s.index, s.uid, s.fmt, s.bpp, s.fps = kind, 0, uid, fmt, bpp, self.fps
        s.width, s.height, s.intrinsics = intr.width, intr.height, intr
        return s

    # -- the depth model -----------------------------------------------------------------------

    def depth_sigma(self, z_m) -> np.ndarray:
        """The model's depth RMS error (m) at distance ``z_m``."""
        z = np.asarray(z_m, np.float64)
        return z * z * SUBPIXEL_PX / (self.stereo_focal_px * BASELINE_M)

    def depth_units(self, depth_m) -> np.ndarray:
        """Rendered depth (m, 0 = nothing) -> the Z16 image the twin streams (noise drawn from
        the twin's generator when ``noise``)."""
        z = np.asarray(depth_m, np.float64)
        valid = np.isfinite(z) & (z >= max(self.min_depth_m, 1e-9))
        z = np.where(valid, z, 0.0)
        if self.noise:
            z = z + self.rng.standard_normal(z.shape) * self.depth_sigma(z)
            valid &= self.rng.random(z.shape) >= self.dropout
        units = np.rint(z / DEPTH_UNITS_M)
        valid &= (units > 0) & (units <= np.iinfo(np.uint16).max)
        return np.where(valid, units, 0).astype(np.uint16)

    # -- streaming -----------------------------------------------------------------------------

    def unplug(self) -> None:
        self.connected = False

    def plug(self) -> None:
        self.connected = True

    def _check(self, rgb, depth) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.intrinsics.height, self.intrinsics.width
        rgb, depth = np.asarray(rgb), np.asarray(depth)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"the twin's render gave rgb {rgb.dtype} {rgb.shape}, expected uint8 {(h, w, 3)}")
        if depth.shape != (h, w):
            raise ValueError(f"the twin's render gave depth of shape {depth.shape}, expected {(h, w)}")
        return np.ascontiguousarray(rgb), depth

    def push(self) -> int | None:
        """Render one pair and stream it; its frame number (None when unplugged)."""
        if not self.connected:
            return None
        n = self.frame_number
        t_ms = round((self.clock() if self.clock is not None else n / self.fps) * 1e6) / 1e3   # whole us
        rgb, depth = self._check(*self.render())
        z16 = self.depth_units(depth)
        try:
            self._send(self.color_sensor, self.color_profile, rgb, 3, n, t_ms)
            self._send(self.depth_sensor, self.depth_profile, z16, 2, n, t_ms)
        except RuntimeError as e:
            raise CameraError(f"the camera twin could not stream frame {n} ({' '.join(str(e).split())}): "
                              f"close the camera and open it again") from None
        self.frame_number += 1
        return n

    def _send(self, sensor, profile, pixels: np.ndarray, bpp: int, number: int, t_ms: float) -> None:
        f = self._software_frame()
        f.pixels, f.bpp, f.stride = pixels, bpp, pixels.shape[1] * bpp
        f.timestamp, f.domain, f.frame_number, f.profile = t_ms, self._domain, number, profile
        if bpp == 2:
            f.depth_units = DEPTH_UNITS_M
        sensor.on_video_frame(f)
