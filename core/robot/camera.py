"""The wrist camera (no bpy): an Intel RealSense D435's colour and aligned depth through
pyrealsense2, from a real camera, a recording, or the digital twin (:mod:`.twin_camera`).

:class:`RealSenseCamera` hides where frames come from; a caller only grabs::

    with RealSenseCamera.open_device() as cam:     # or open_bag(path) / open_twin(twin)
        frame = cam.grab()                          # Frame: rgb, depth (m, aligned), timestamp, index

- A real D435 streams through ``rs.pipeline``: RGB8 colour and Z16 depth at the same size and
  rate, depth aligned to colour with ``rs.align``. The colour camera's auto exposure runs for a
  warm-up, then exposure is locked (manual, matched to the brightness auto exposure reached) and
  white balance fixed for the rest of the scan, so every view is exposed alike; or a fixed
  exposure is given.
- A recording plays from its playback device (what ``config.enable_device_from_file`` resolves
  to), not in real time (every frame, as fast as it is grabbed) and once (no repeat), colour and
  depth paired in stream order (:class:`_Streams`) and aligned as live. pyrealsense2 2.59 records
  ROS2 ``.db3`` files (its recorder refuses any other name) and still plays legacy ROS1 ``.bag``
  files; both open here.
- The twin is an ``rs.software_device``: each grab asks it to render and push one colour/depth
  pair, and the pair is read back from its sensors as pyrealsense2 frames (see :mod:`.twin_camera`).

Depth is metres (float32, 0 = no depth): the stream's Z16 units times the depth scale the device
reports (``get_depth_scale``). When the depth stream already has the colour stream's intrinsics
and an identity extrinsic (the twin, and its recordings), it is aligned already and ``rs.align``
is skipped: run on identical geometry its pixel-footprint splatting leaves a grid of holes (5 % of
the pixels measured) instead of the identity.

:meth:`RealSenseCamera.record` writes what the camera streams to a recording, atomically: to a
hidden temporary name beside the target, renamed on :meth:`~RealSenseCamera.close`.
"""
from __future__ import annotations

from dataclasses import dataclass
import gc
import os
from pathlib import Path
import queue
import threading
import time
import uuid

import numpy as np

WARMUP_FRAMES = 30          # frames of auto exposure before it is locked (1 s at 30 fps)
COLOR_EXPOSURE_STEP_US = 100.0   # the D4xx colour sensor's exposure option counts 100 us steps


class CameraError(RuntimeError):
    """The camera cannot deliver; the message is one line saying what happened and what to do."""


def _rs():
    """pyrealsense2, imported on first use. Its wheel links the system's libusb-1.0; on a machine
    without one, libusb-package's copy (same soname) is loaded first."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        if "libusb" not in str(e):
            raise CameraError("pyrealsense2 is not installed, which the RealSense camera needs: "
                              "pip install pyrealsense2") from None
        if not _load_libusb():
            raise CameraError("pyrealsense2 needs libusb-1.0, which this machine lacks: "
                              "pip install libusb-package (or apt-get install libusb-1.0-0)") from None
        import pyrealsense2 as rs
    return rs


def _load_libusb() -> bool:
    """Load libusb-package's libusb-1.0 process-wide (True), so a library linking it finds it."""
    import ctypes
    try:
        import libusb_package
        path = libusb_package.get_library_path()
        if path is None:
            return False
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError):
        return False
    return True


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour stream, in pixels. RealSense convention: the principal
    point (cx, cy) counts pixel centres from 0. Zero lens distortion (the D435 colour stream's;
    :meth:`from_rs` refuses a stream that reports any)."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_rs(cls, intr) -> "Intrinsics":
        coeffs = [float(c) for c in intr.coeffs]
        if any(abs(c) > 1e-6 for c in coeffs):
            raise CameraError(f"the colour stream reports lens distortion {coeffs}: Auto3R takes the D435's "
                              f"undistorted colour stream; use a D435")
        return cls(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy), float(intr.ppx),
                   float(intr.ppy))


@dataclass
class Frame:
    """One colour/depth pair. ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres aligned to
    the colour image, 0 = no depth; ``timestamp`` the frame's own time in seconds (microsecond
    resolution, as recordings keep it); ``index`` its frame number; ``host_time`` when it was
    exposed on the host's monotonic clock (the arm's feedback clock), from a global-time stamp,
    or None when the camera's clock is its own (hardware_clock: enable its global time)."""
    rgb: np.ndarray
    depth: np.ndarray
    timestamp: float
    index: int
    intrinsics: Intrinsics
    host_time: float | None = None


def _rgb(rs, frame) -> np.ndarray:
    data = np.asanyarray(frame.get_data())
    fmt = frame.profile.format()
    if fmt == rs.format.rgb8:
        return np.array(data, np.uint8)
    if fmt == rs.format.bgr8:
        return np.array(data[..., ::-1], np.uint8)
    if fmt in (rs.format.rgba8, rs.format.bgra8):
        return np.array(data[..., :3] if fmt == rs.format.rgba8 else data[..., 2::-1], np.uint8)
    raise CameraError(f"the colour stream is {fmt}, which Auto3R cannot read: record colour as RGB8")


def _frame(rs, color, depth, scale: float, intrinsics: Intrinsics) -> Frame:
    rgb = _rgb(rs, color)
    z = np.asanyarray(depth.get_data())
    if z.shape != rgb.shape[:2]:
        raise CameraError(f"the depth image is {z.shape[1]}x{z.shape[0]} and the colour image "
                          f"{rgb.shape[1]}x{rgb.shape[0]}: the depth was not aligned to colour")
    stamp = round(color.get_timestamp() * 1e3) / 1e6
    host = None
    if color.get_frame_timestamp_domain() in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
        host = stamp - (time.time() - time.monotonic())     # the epoch's seconds on the monotonic clock
    return Frame(rgb, z.astype(np.float32) * np.float32(scale), stamp, int(color.get_frame_number()), intrinsics,
                 host)


def _already_aligned(depth_profile, color_profile) -> bool:
    """Whether depth has the colour stream's intrinsics and an identity extrinsic to it."""
    d, c = depth_profile.get_intrinsics(), color_profile.get_intrinsics()
    same = (d.width, d.height) == (c.width, c.height) and np.allclose(
        [d.fx, d.fy, d.ppx, d.ppy], [c.fx, c.fy, c.ppx, c.ppy], rtol=0, atol=1e-4)
    try:
        e = depth_profile.get_extrinsics_to(color_profile)
    except RuntimeError:
        return False
    return same and np.allclose(e.rotation, np.eye(3).ravel(), atol=1e-7) and np.allclose(e.translation, 0, atol=1e-7)


class _Timeout(Exception):
    """No frame came in time (grab words the error)."""


class _End(Exception):
    """A recording has no more frames."""


class _Pipeline:
    """A real camera through ``rs.pipeline`` (its syncer pairs colour and depth). ``make_config()``:
    a fresh ``rs.config`` for its streams."""

    def __init__(self, rs, ctx, make_config):
        self.rs, self.make_config = rs, make_config
        self.pipe = rs.pipeline(ctx)
        self.start()

    def start(self, record_to: Path | None = None) -> None:
        rs = self.rs
        config = self.make_config()
        if record_to is not None:
            config.enable_record_to_file(str(record_to))
        profile = self.pipe.start(config)
        self.device = profile.get_device()
        try:
            color = profile.get_stream(rs.stream.color).as_video_stream_profile()
            depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
            self.depth_scale = self.device.first_depth_sensor().get_depth_scale()
            self.color_sensor = self.device.first_color_sensor()
            self.intrinsics = Intrinsics.from_rs(color.get_intrinsics())
        except Exception:
            self.pipe.stop()
            raise
        self.align = None if _already_aligned(depth, color) else rs.align(rs.stream.color)

    def pair(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        for _ in range(64):   # frames queued before this call (during the arm's move) are dropped first
            if not self.pipe.poll_for_frames():
                break
        while True:
            ok, fs = self.pipe.try_wait_for_frames(max(1, int(max(0.0, deadline - time.monotonic()) * 1000)))
            if ok:
                if self.align is not None:
                    fs = self.align.process(fs)
                color, depth = fs.get_color_frame(), fs.get_depth_frame()
                if color and depth:
                    return color, depth
            if time.monotonic() >= deadline:
                raise _Timeout

    def record(self, tmp: Path) -> None:
        self.pipe.stop()
        try:
            self.start(tmp)
        except RuntimeError:
            self.start()   # stream on, unrecorded
            raise

    def close(self) -> None:
        self.pipe.stop()


class _Streams:
    """A colour and a depth sensor streamed into one bounded queue each, paired in stream order:
    a colour frame takes the depth frame with its frame number and timestamp (the twin's pairs),
    else the depth frame nearest in time (a real camera's, whose streams count apart). The
    callbacks block while a queue is full, so a playback not in real time waits for the reader
    instead of dropping frames; deterministic, unlike ``rs.pipeline``'s syncer in that mode (it
    drops the first frame at random and pairs irregularly timed frames with their neighbours)."""

    def __init__(self, rs, color, depth, playback=None):
        self.rs, self.playback, self.sensors = rs, playback, ()
        self.closed = threading.Event()
        self.busy = _Busy()   # callbacks still running (a playback's keep running after its end)
        self.queues = (queue.Queue(4), queue.Queue(4))
        self.held = [None, None]   # a frame taken from a queue, not yet used
        try:
            for (sensor, profile), q in zip((color, depth), self.queues):
                sensor.open(profile)
                self.sensors += (sensor,)
            if playback is not None:   # else the reader starts with the first sensor and the
                playback.pause()       # other one misses its first frame (1 replay in 8 measured)
            for sensor, q in zip(self.sensors, self.queues):
                sensor.start(_sink(q, self.closed, self.busy))
            if playback is not None:
                playback.resume()
        except RuntimeError as e:
            self.close()
            raise CameraError(f"the camera's sensors cannot stream ({_one_line(e)}): close whatever streams "
                              f"them first") from None

    def _peek(self, k: int, deadline: float):
        while self.held[k] is None:
            try:
                self.held[k] = self.queues[k].get(timeout=0.02)
            except queue.Empty:
                if self.playback is not None and self.playback.current_status() == self.rs.playback_status.stopped:
                    try:   # the reader is done: what it handed over arrives within this
                        self.held[k] = self.queues[k].get(timeout=0.25)
                    except queue.Empty:
                        raise _End from None
                elif time.monotonic() >= deadline:
                    raise _Timeout
        return self.held[k]

    def _take(self, k: int):
        frame, self.held[k] = self.held[k], None
        return frame

    def pair(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        self._peek(0, deadline)
        color = self._take(0)
        before = None
        while True:
            try:
                d = self._peek(1, deadline)
            except _End:
                if before is None:
                    raise
                return color, before
            key = (d.get_frame_number(), d.get_timestamp())
            if key == (color.get_frame_number(), color.get_timestamp()):
                return color, self._take(1)
            if d.get_timestamp() > color.get_timestamp() and before is not None:
                t = color.get_timestamp()
                nearer = abs(d.get_timestamp() - t) < abs(before.get_timestamp() - t)
                return color, (self._take(1) if nearer else before)
            before = self._take(1)
            if d.get_timestamp() > color.get_timestamp():   # the first depth frame came after it
                return color, before

    def close(self) -> None:
        self.closed.set()   # unblock the callbacks, so the sensors can stop
        for sensor in self.sensors:
            for stop in (sensor.stop, sensor.close):
                try:
                    stop()
                except RuntimeError:
                    pass   # a playback stops its sensors itself at the end
        # a frame a callback still holds keeps its device alive: wait for them to return, or the
        # last reference may go on librealsense's own thread, which aborts the process (seen once
        # in a loaded test run; 'Resource deadlock avoided' on a destroyed device)
        self.busy.wait_idle(2.0)
        for q in self.queues:   # release the frames here, not on a librealsense thread
            while not q.empty():
                q.get_nowait()
        self.sensors, self.held, self.queues, self.playback = (), [None, None], (), None


class _Busy:
    """How many sensor callbacks are running, and a wait until none is."""

    def __init__(self):
        self.n, self.cond = 0, threading.Condition()

    def __enter__(self):
        with self.cond:
            self.n += 1

    def __exit__(self, *exc):
        with self.cond:
            self.n -= 1
            self.cond.notify_all()

    def wait_idle(self, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.n == 0, timeout_s)


def _sink(q: queue.Queue, closed: threading.Event, busy: _Busy):
    """A sensor callback: the frame into ``q``, waiting while it is full (until ``closed``). It
    holds nothing that owns a device: librealsense may drop it on its own thread, and a device
    destroyed there ends the process ('Resource deadlock avoided'); ``busy`` counts it while it runs."""
    def put(frame) -> None:
        with busy:
            frame.keep()
            while not closed.is_set():
                try:
                    return q.put(frame, timeout=0.05)
                except queue.Full:
                    pass
    return put


def _composer(rs):
    """Colour + depth -> one ``rs.frameset`` (what ``rs.align`` takes), made by a processing block."""
    pair, out = [], rs.frame_queue(1, keep_frames=True)
    block = rs.processing_block(lambda f, source: source.frame_ready(source.allocate_composite_frame(pair)))
    block.start(out)

    def compose(color, depth):
        pair[:] = [color, depth]
        try:
            block.invoke(color)
            return out.wait_for_frame(1000).as_frameset()
        finally:
            pair.clear()
    return compose


class _Playback:
    """A recording played by its playback device (``context.load_device``, the device
    ``config.enable_device_from_file`` resolves to), once and not in real time."""

    def __init__(self, rs, path: Path):
        self.rs, self.path, self.played = rs, path, 0
        self.ctx = rs.context()
        self.device = self.ctx.load_device(str(path))
        self.playback = self.device.as_playback()
        self.playback.set_real_time(False)
        found = {}
        for sensor in self.device.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() in (rs.stream.color, rs.stream.depth) and p.stream_type() not in found:
                    found[p.stream_type()] = (sensor, p.as_video_stream_profile())
        missing = [k.name for k in (rs.stream.color, rs.stream.depth) if k not in found]
        if missing:
            raise CameraError(f"it has no {' or '.join(missing)} stream")
        color, depth = found[rs.stream.color], found[rs.stream.depth]
        self.intrinsics = Intrinsics.from_rs(color[1].get_intrinsics())
        self.depth_scale = depth[0].as_depth_sensor().get_depth_scale()
        self.align = None if _already_aligned(depth[1], color[1]) else (rs.align(rs.stream.color), _composer(rs))
        self.streams = _Streams(rs, color, depth, self.playback)

    def pair(self, timeout_s: float):
        try:
            color, depth = self.streams.pair(timeout_s)
        except _End:
            raise CameraError(f"the recording {self.path} has no more frames ({self.played} played): it "
                              f"ends there") from None
        self.played += 1
        if self.align is not None:
            fs = self.align[0].process(self.align[1](color, depth))
            color, depth = fs.get_color_frame(), fs.get_depth_frame()
        return color, depth

    def record(self, tmp: Path) -> None:
        raise CameraError("a recording is not recorded again: copy its file instead")

    def close(self) -> None:
        self.streams.close()
        self.streams = self.device = self.playback = None


class _Twin:
    """A :class:`~.twin_camera.CameraTwin`: each grab has the twin render and push one pair, read
    back from its software sensors. Recording wraps the software device in an ``rs.recorder`` and
    streams from the recorder's sensors instead, which write each frame to the file as it passes."""

    def __init__(self, rs, twin):
        self.rs, self.twin, self.recorder = rs, twin, None
        self.intrinsics = Intrinsics.from_rs(twin.color_profile.get_intrinsics())
        self.depth_scale = twin.depth_sensor.as_depth_sensor().get_depth_scale()
        self.color_sensor = twin.color_sensor
        self.streams = self._stream(twin.color_sensor, twin.depth_sensor)

    def _stream(self, color_sensor, depth_sensor) -> _Streams:
        return _Streams(self.rs, (color_sensor, self.twin.color_profile), (depth_sensor, self.twin.depth_profile))

    def pair(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        number = self.twin.push()   # None: the twin is unplugged, nothing comes
        while True:
            color, depth = self.streams.pair(max(0.0, deadline - time.monotonic()))
            if number is not None and color.get_frame_number() == number:   # not one left by a timed-out grab
                return color, depth

    def record(self, tmp: Path) -> None:
        recorder = self.rs.recorder(str(tmp), self.twin.device)   # refused: the plain streams stay on
        self.streams.close()
        self.recorder = recorder
        info = self.rs.camera_info.name
        by_name = {s.get_info(info): s for s in recorder.query_sensors()}
        self.streams = self._stream(by_name[self.twin.color_sensor.get_info(info)],
                                    by_name[self.twin.depth_sensor.get_info(info)])

    def close(self) -> None:
        self.streams.close()
        # the recorder finishes its file when it is destroyed: drop every handle on it
        self.streams = self.recorder = None
        gc.collect()


class RealSenseCamera:
    """A D435's colour and aligned depth, from :meth:`open_device`, :meth:`open_bag` or
    :meth:`open_twin`. ``intrinsics``: the colour stream's (:class:`Intrinsics`); ``depth_scale``:
    metres per depth unit, from the device."""

    def __init__(self, source, name: str):
        self._source, self.name = source, name
        self.intrinsics: Intrinsics = source.intrinsics
        self.depth_scale: float = float(source.depth_scale)
        self.exposure_us: float | None = None
        self._recording: tuple[Path, Path] | None = None   # (temporary, final)

    # -- constructors --------------------------------------------------------------------------

    @classmethod
    def open_device(cls, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30,
                    exposure_us: float | None = None, warmup_frames: int = WARMUP_FRAMES) -> "RealSenseCamera":
        """A real D435 (the first one found, or the one with ``serial``). Auto exposure runs for
        ``warmup_frames`` frames, then is locked at what it found; ``exposure_us``: a fixed
        colour exposure instead (the D435 sets it in 100 us steps)."""
        rs = _rs()
        ctx = rs.context()
        serials = [d.get_info(rs.camera_info.serial_number) for d in ctx.query_devices()]
        if not serials:
            raise CameraError("no RealSense camera found: plug the D435 into a USB 3 port (check with "
                              "realsense-viewer)")
        if serial is not None and str(serial) not in serials:
            raise CameraError(f"no RealSense camera with serial {serial} (found {', '.join(serials)}): give one "
                              f"of those, or plug that camera in")
        serial = str(serial) if serial is not None else serials[0]

        def make_config():
            config = rs.config()
            config.enable_device(serial)
            config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
            config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
            return config
        try:
            source = _Pipeline(rs, ctx, make_config)
        except RuntimeError as e:
            raise CameraError(f"the RealSense camera {serial} cannot stream {width}x{height} colour and depth at "
                              f"{fps} fps ({_one_line(e)}): use 640x480 at 30 fps on a USB 3 port") from None
        return cls(source, f"RealSense {serial}")._settled(exposure_us, warmup_frames)

    @classmethod
    def open_bag(cls, path) -> "RealSenseCamera":
        """Play a recording (``.db3``, or a legacy ``.bag``) once, every frame, not in real time."""
        rs = _rs()
        path = Path(path)
        if not path.is_file():
            raise CameraError(f"no recording at {path}: give the path of a .db3 (or .bag) the camera recorded")
        try:
            source = _Playback(rs, path)
        except (RuntimeError, CameraError) as e:
            raise CameraError(f"{path} is not a RealSense recording with colour and depth "
                              f"({_one_line(e)}): give a .db3 (or .bag) the camera recorded") from None
        return cls(source, f"recording {path.name}")

    @classmethod
    def open_twin(cls, twin, exposure_us: float | None = None, warmup_frames: int = 0) -> "RealSenseCamera":
        """Frames from a :class:`~.twin_camera.CameraTwin` (rendered on each grab). Its exposure
        is settled as a camera's (no warm-up by default: each warm-up frame is a render)."""
        return cls(_Twin(_rs(), twin), "camera twin")._settled(exposure_us, warmup_frames)

    # -- use -----------------------------------------------------------------------------------

    def grab(self, timeout_s: float = 2.0) -> Frame:
        """The next colour/depth pair; :class:`CameraError` if none comes within ``timeout_s``."""
        if self._source is None:
            raise CameraError("the camera is closed: open it again")
        try:
            color, depth = self._source.pair(float(timeout_s))
        except _Timeout:
            raise CameraError(f"the camera sent no frame for {timeout_s:.1f} s: check its USB cable, then "
                              f"resume with auto3r scan --resume OUT") from None
        return _frame(_rs(), color, depth, self.depth_scale, self.intrinsics)

    @property
    def recording(self) -> Path | None:
        """The file being recorded (it appears there on close), or None."""
        return self._recording[1] if self._recording else None

    def record(self, path) -> Path:
        """Record everything streamed from now on to ``path`` (pyrealsense2 2.59: a ``.db3``);
        written under a temporary name and renamed to ``path`` on :meth:`close`."""
        if self._source is None:
            raise CameraError("the camera is closed: open it again")
        if self._recording:
            raise CameraError(f"the camera is already recording to {self._recording[1]}: close it first")
        path = Path(path)
        if not path.parent.is_dir():
            raise CameraError(f"cannot record to {path}: the folder {path.parent} does not exist; create it")
        tmp = path.parent / f".{path.stem}.{uuid.uuid4().hex[:8]}.part{path.suffix}"
        try:
            self._source.record(tmp)
        except RuntimeError as e:
            if isinstance(e, CameraError):
                raise
            Path(tmp).unlink(missing_ok=True)
            raise CameraError(f"cannot record to {path} ({_one_line(e)}): name it *.db3 in a writable "
                              f"folder") from None
        self._recording = (tmp, path)
        return path

    def close(self) -> None:
        """Stop streaming; a recording is finished and renamed to its name."""
        source, self._source = self._source, None
        if source is None:
            return
        try:
            source.close()
        finally:
            source = None
            gc.collect()
            if self._recording:
                tmp, path = self._recording
                self._recording = None
                if tmp.exists():
                    os.replace(tmp, path)

    def __enter__(self) -> "RealSenseCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- a real camera's exposure --------------------------------------------------------------

    def _settled(self, exposure_us: float | None, warmup_frames: int) -> "RealSenseCamera":
        try:
            self._settle_exposure(exposure_us, warmup_frames)
        except BaseException:
            self.close()
            raise
        return self

    def _settle_exposure(self, exposure_us: float | None, warmup_frames: int) -> None:
        """A fixed ``exposure_us``; or auto exposure for ``warmup_frames`` frames, then manual
        exposure matched to the brightness it reached (see :meth:`_match_brightness`), white
        balance fixed too, for the rest of the scan."""
        rs = _rs()
        sensor = self._source.color_sensor
        if not sensor.supports(rs.option.exposure):
            return
        r = sensor.get_option_range(rs.option.exposure)
        if exposure_us is not None:
            lo, hi = r.min * COLOR_EXPOSURE_STEP_US, r.max * COLOR_EXPOSURE_STEP_US
            if not lo <= float(exposure_us) <= hi:
                raise CameraError(f"a colour exposure of {exposure_us:g} us is outside the camera's {lo:g} .. "
                                  f"{hi:g} us: give one within it, or none for auto exposure")
            _set(sensor, rs.option.enable_auto_exposure, 0)
            _set(sensor, rs.option.exposure, round(float(exposure_us) / COLOR_EXPOSURE_STEP_US))
        target = None
        for _ in range(max(0, int(warmup_frames))):
            target = _luma(self.grab(5.0).rgb)
        if exposure_us is None:
            _set(sensor, rs.option.enable_auto_exposure, 0)
            _set(sensor, rs.option.enable_auto_white_balance, 0)
            if target is not None:
                self._match_brightness(sensor, target, r.min, r.max)
        self.exposure_us = float(sensor.get_option(rs.option.exposure)) * COLOR_EXPOSURE_STEP_US

    def _match_brightness(self, sensor, target: float, lo: float, hi: float, rounds: int = 4,
                          settle: int = 4) -> None:
        """Manual exposure giving the mean brightness ``target`` auto exposure reached. The
        D435's colour sensor reports neither its auto exposure (``get_option`` keeps the manual
        value while auto is on) nor its actual exposure in metadata, so the lock is measured:
        brightness ~ exposure, a few proportional steps, ``settle`` frames each (a new exposure
        takes up to 5 frames to show)."""
        option = _rs().option.exposure
        value = sensor.get_option(option)
        for _ in range(rounds):
            for _ in range(settle):
                luma = _luma(self.grab(5.0).rgb)
            if luma < 1.0 or target < 1.0 or abs(luma / target - 1.0) < 0.05:
                return
            value = float(np.clip(round(value * np.clip(target / luma, 0.25, 4.0)), lo, hi))
            _set(sensor, option, value)


def _luma(rgb: np.ndarray) -> float:
    return float(np.mean(rgb[::4, ::4] @ np.array([0.299, 0.587, 0.114])))


def _set(sensor, option, value) -> None:
    if sensor.supports(option):
        try:
            sensor.set_option(option, float(value))
        except RuntimeError as e:
            raise CameraError(f"the camera refused {option.name} = {value:g} ({_one_line(e)}): unplug and replug "
                              f"it, then open it again") from None
