"""The wrist camera through the real pyrealsense2: the D435 twin (an rs.software_device) read by
RealSenseCamera exactly as a camera is (shape, intrinsics, bit-exact colour, the depth noise
model, holes), recorded to a file that plays back bit for bit, twice alike; readable one-line
errors for a missing or garbage recording, a camera that sends nothing, and no camera at all."""
from __future__ import annotations

import importlib.util
import sys
import time

import numpy as np
import pytest

if importlib.util.find_spec("pyrealsense2") is None:
    pytest.skip("needs pyrealsense2", allow_module_level=True)
from auto3r.core.robot.camera import CameraError, Frame, Intrinsics, RealSenseCamera, _rs  # noqa: E402
from auto3r.core.robot.twin_camera import (BASELINE_M, DEPTH_UNITS_M, STEREO_FOCAL_PX_640,  # noqa: E402
                                           SUBPIXEL_PX, CameraTwin)
from auto3r.core.robot.piper import d435_intrinsics  # noqa: E402

rs = _rs()   # with libusb-package's libusb-1.0 where the system has none

H, W = 480, 640
PLANE_M, SQUARE_M, NEAR_M = 1.0, 0.6, 0.15
SQUARE = (slice(140, 340), slice(220, 420))   # a textured square in front of the plane
NEAR = (slice(20, 80), slice(20, 120))        # closer than the D435's minimum range
EMPTY = (slice(400, 480), slice(560, 640))    # nothing hit


def scene(shift: int = 0):
    """A plane at 1 m with a textured square at 0.6 m, a patch at 0.15 m and an empty corner;
    ``shift`` moves the texture (one image per frame)."""
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.stack([(u * 255) // (W - 1), (v * 255) // (H - 1), np.full_like(u, 40)], -1).astype(np.uint8)
    checker = (((u + shift) // 16 + v // 16) % 2).astype(bool)
    rgb[SQUARE][checker[SQUARE]] = (250, 30, 200)
    depth = np.full((H, W), PLANE_M, np.float32)
    depth[SQUARE] = SQUARE_M
    depth[NEAR] = NEAR_M
    depth[EMPTY] = 0.0
    return rgb, depth


class Moving:
    """A render whose texture moves one pixel per frame; keeps what it drew."""

    def __init__(self):
        self.drawn = []

    def __call__(self):
        self.drawn.append(scene(len(self.drawn)))
        return self.drawn[-1]


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert msg and "\n" not in msg, repr(msg)
    return msg


def test_twin_frame_arrives_through_pyrealsense2():
    given = Intrinsics(W, H, 600.25, 604.5, 321.75, 239.125)
    render = Moving()
    twin = CameraTwin(render, intrinsics=given, seed=7)
    with RealSenseCamera.open_twin(twin) as cam:
        assert cam.intrinsics == given   # values exact in float32, as rs2_intrinsics holds them
        assert cam.depth_scale == pytest.approx(0.001, rel=1e-6)
        frames = [cam.grab() for _ in range(3)]
    for k, f in enumerate(frames):
        assert isinstance(f, Frame) and f.intrinsics == given
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
        assert np.array_equal(f.rgb, render.drawn[k][0]), "colour is not bit-exact"
        assert f.index == k and f.timestamp == pytest.approx(k / 30, abs=1e-6)
    assert not np.array_equal(frames[0].rgb, frames[1].rgb)


def test_twin_depth_follows_the_d435_noise_model():
    twin = CameraTwin(lambda: scene(), seed=1)
    with RealSenseCamera.open_twin(twin) as cam:
        frames = [cam.grab() for _ in range(2)]
    depth = np.stack([f.depth for f in frames])
    plane = np.ones((H, W), bool)
    for region in (SQUARE, NEAR, EMPTY):
        plane[region] = False
    square = np.zeros((H, W), bool)
    square[SQUARE] = True
    for mask, z in ((plane, PLANE_M), (square, SQUARE_M)):
        d = depth[:, mask]
        hit = d > 0
        err = d[hit] - z
        sigma = z * z * SUBPIXEL_PX / (STEREO_FOCAL_PX_640 * BASELINE_M)
        assert twin.depth_sigma(z) == pytest.approx(sigma)
        expected_rms = np.sqrt(sigma ** 2 + DEPTH_UNITS_M ** 2 / 12)   # plus 1 mm quantisation
        assert abs(err.mean()) < 4 * expected_rms / np.sqrt(err.size) + 2e-5, (z, err.mean())
        assert np.sqrt(np.mean(err ** 2)) == pytest.approx(expected_rms, rel=0.03), z
        assert 0.0005 < 1 - hit.mean() < 0.01, "dropouts: a few, at random"
        assert np.allclose(d[hit] / DEPTH_UNITS_M, np.rint(d[hit] / DEPTH_UNITS_M), atol=1e-3), "1 mm units"
    assert (depth[:, NEAR[0], NEAR[1]] == 0).all(), "holes closer than 0.2 m"
    assert (depth[:, EMPTY[0], EMPTY[1]] == 0).all()
    assert not np.array_equal(depth[0], depth[1]), "each frame draws new noise"


def test_twin_noise_is_seeded_and_can_be_switched_off():
    def grab(**kw):
        with RealSenseCamera.open_twin(CameraTwin(lambda: scene(), **kw)) as cam:
            return cam.grab().depth
    a, b, c = grab(seed=3), grab(seed=3), grab(seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    exact = grab(noise=False)
    truth = scene()[1]
    seen = truth >= 0.2
    assert (exact[seen] > 0).all(), "noise off: no dropouts"
    assert np.abs(exact[seen] - truth[seen]).max() <= 0.5e-3 + 1e-6, "noise off: exact to 1 mm"
    assert (exact[~seen] == 0).all()


def test_record_then_replay_bit_for_bit_twice(tmp_path):
    path = tmp_path / "scan.db3"
    t0 = 1234.567891
    ticks = iter(t0 + 0.0331 * k + 1e-7 * k * k for k in range(100))
    twin = CameraTwin(Moving(), seed=5, clock=lambda: next(ticks))
    with RealSenseCamera.open_twin(twin) as cam:
        cam.grab()                        # before the recording: not in it
        assert cam.record(path) == path and cam.recording == path
        live = [cam.grab() for _ in range(6)]
        assert not path.exists(), "the recording appears only when it is complete"
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == ["scan.db3"], "no temporary left"
    assert [f.index for f in live] == list(range(1, 7))
    assert live[0].timestamp == pytest.approx(t0 + 0.0331, abs=1e-6)
    replays = []
    for _ in range(2):
        with RealSenseCamera.open_bag(path) as cam:
            assert cam.intrinsics == live[0].intrinsics and cam.depth_scale == pytest.approx(0.001, rel=1e-6)
            replays.append([cam.grab() for _ in range(len(live))])
            t = time.monotonic()
            with pytest.raises(CameraError) as e:
                cam.grab()
            assert "no more frames" in one_line(e) and time.monotonic() - t < 1.5
    for replay in replays:
        for a, b in zip(live, replay):
            assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
            assert a.depth.dtype == b.depth.dtype and (a.index, a.timestamp) == (b.index, b.timestamp)
    assert len(set(f.rgb.tobytes() for f in live)) == len(live), "every frame differs"


def test_the_sdk_pipeline_plays_the_recording_too(tmp_path):
    """What rs.config.enable_device_from_file + rs.pipeline (realsense-viewer, other tools) make of
    a twin recording: the same pixels (its syncer may drop the first frame in this mode)."""
    path = tmp_path / "scan.db3"
    with RealSenseCamera.open_twin(CameraTwin(Moving(), seed=2)) as cam:
        cam.record(path)
        live = {f.index: f for f in (cam.grab() for _ in range(5))}
    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(config)
    profile.get_device().as_playback().set_real_time(False)
    seen = set()
    try:
        while True:
            ok, fs = pipe.try_wait_for_frames(500)
            if not ok:
                break
            c, d = fs.get_color_frame(), fs.get_depth_frame()
            if c and d and c.get_frame_number() == d.get_frame_number():
                f = live[c.get_frame_number()]
                assert np.array_equal(np.asanyarray(c.get_data()), f.rgb)
                assert np.array_equal(np.asanyarray(d.get_data()) * np.float32(cam.depth_scale), f.depth)
                seen.add(c.get_frame_number())
    finally:
        pipe.stop()
    assert len(seen) >= 4, seen


def test_a_recording_with_its_own_depth_camera_is_aligned(tmp_path):
    """A real D435's depth imager has its own intrinsics and sits 15 mm from the colour camera:
    playing such a recording aligns depth to colour with rs.align, as live."""
    color_i = Intrinsics(W, H, 611.5, 611.5, 314.25, 237.75)
    dev = rs.software_device()
    cs, ds = dev.add_sensor("RGB Camera"), dev.add_sensor("Stereo Module")
    profiles = []
    for sensor, kind, fmt, bpp, uid, (f, cx, cy) in (
            (cs, rs.stream.color, rs.format.rgb8, 3, 0, (611.5, 314.25, 237.75)),
            (ds, rs.stream.depth, rs.format.z16, 2, 1, (383.0, 320.0, 240.0))):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, f, f, cx, cy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        st = rs.video_stream()
        st.type, st.index, st.uid, st.fmt, st.bpp, st.fps, st.width, st.height, st.intrinsics = (
            kind, 0, uid, fmt, bpp, 30, W, H, intr)
        profiles.append(sensor.add_video_stream(st).as_video_stream_profile())
    ds.add_read_only_option(rs.option.depth_units, 0.001)
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [-0.015, 0.0, 0.0]
    profiles[1].register_extrinsics_to(profiles[0], ext)
    path = tmp_path / "d435.db3"
    rec = rs.recorder(str(path), dev)
    rsensors = rec.query_sensors()
    for sensor, p in zip(rsensors, profiles):
        sensor.open(p)
        sensor.start(lambda f: None)
    rgb = scene()[0]
    z16 = np.zeros((H, W), np.uint16)
    z16[140:340, 220:420] = 800        # a patch at 0.8 m in the depth camera's image
    for n in range(2):
        for sensor, p, px, bpp in ((cs, profiles[0], rgb, 3), (ds, profiles[1], z16, 2)):
            fr = rs.software_video_frame()
            fr.pixels, fr.bpp, fr.stride, fr.timestamp, fr.frame_number, fr.profile = px, bpp, W * bpp, n * 33.3, n, p
            fr.domain = rs.timestamp_domain.hardware_clock
            if bpp == 2:
                fr.depth_units = 0.001
            sensor.on_video_frame(fr)
    time.sleep(0.1)
    for sensor in rsensors:
        sensor.stop()
        sensor.close()
    del rec, rsensors, sensor
    with RealSenseCamera.open_bag(path) as cam:
        assert cam.intrinsics == color_i
        frames = [cam.grab(), cam.grab()]
    for k, f in enumerate(frames):
        assert f.index == k and np.array_equal(f.rgb, rgb)
        assert f.depth.shape == (H, W)
        rows, cols = np.nonzero(f.depth)
        # the patch seen from the colour camera: u = 611.5 * ((u_d - 320) / 383 - 0.015 / 0.8) + 314.25
        u = lambda ud: 611.5 * ((ud - 320) / 383 - 0.015 / 0.8) + 314.25   # noqa: E731
        v = lambda vd: 611.5 * (vd - 240) / 383 + 237.75                   # noqa: E731
        assert abs(cols.min() - u(219.5)) < 2 and abs(cols.max() - u(419.5)) < 2, (cols.min(), cols.max())
        assert abs(rows.min() - v(139.5)) < 2 and abs(rows.max() - v(339.5)) < 2, (rows.min(), rows.max())
        assert np.allclose(f.depth[rows, cols], 0.8, atol=1e-6)
        assert len(rows) > 0.95 * (u(420) - u(220)) * (v(340) - v(140)), "the patch, filled"


def test_exposure_is_locked_or_fixed():
    twin = CameraTwin(lambda: scene())
    o = rs.option
    with RealSenseCamera.open_twin(twin, warmup_frames=2) as cam:
        sensor = twin.color_sensor
        assert sensor.get_option(o.enable_auto_exposure) == 0 and sensor.get_option(o.enable_auto_white_balance) == 0
        assert sensor.get_option(o.exposure) == 156 and cam.exposure_us == 15600
        assert cam.grab().index == 6, "two warm-up frames, then four to check the locked brightness"
    with RealSenseCamera.open_twin(twin, exposure_us=8000) as cam:
        assert twin.color_sensor.get_option(o.exposure) == 80 and cam.exposure_us == 8000
    with pytest.raises(CameraError) as e:
        RealSenseCamera.open_twin(twin, exposure_us=5e6)
    assert "outside the camera's 100 .. 1e+06 us" in one_line(e)
    with RealSenseCamera.open_twin(twin) as cam:   # the failed open let go of the twin
        assert cam.grab().rgb.shape == (H, W, 3)


def test_auto_exposure_is_locked_at_the_brightness_it_reached():
    """The D435's colour sensor does not report what auto exposure chose: the lock matches the
    brightness. Here the scene answers to the twin's exposure register as a camera would: auto
    exposure lands on 31.2 ms; manual exposure makes the image darker or brighter in proportion."""
    base, depth = scene()
    base = base.astype(np.float64) * 0.4
    twin = None

    def render():
        s = twin.color_sensor
        auto = s.get_option(rs.option.enable_auto_exposure) == 1
        gain = 1.0 if auto else s.get_option(rs.option.exposure) / 312.0
        return np.clip(np.round(base * gain), 0, 255).astype(np.uint8), depth
    twin = CameraTwin(render)
    target = np.mean(np.round(base) @ [0.299, 0.587, 0.114])
    with RealSenseCamera.open_twin(twin, warmup_frames=3) as cam:
        assert twin.color_sensor.get_option(rs.option.enable_auto_exposure) == 0
        assert cam.exposure_us == pytest.approx(31200, rel=0.03)
        luma = np.mean(cam.grab().rgb @ [0.299, 0.587, 0.114])
        assert luma == pytest.approx(target, rel=0.03)


def test_recording_errors(tmp_path):
    twin = CameraTwin(lambda: scene())
    with RealSenseCamera.open_twin(twin) as cam:
        with pytest.raises(CameraError) as e:
            cam.record(tmp_path / "missing" / "scan.db3")
        assert "does not exist" in one_line(e)
        with pytest.raises(CameraError) as e:
            cam.record(tmp_path / "scan.bag")   # pyrealsense2 2.59 records ROS2 .db3 only
        assert ".db3" in one_line(e)
        assert list(tmp_path.iterdir()) == []
        assert cam.recording is None and cam.grab().index == 0, "still streaming"
        with pytest.raises(CameraError) as e:
            RealSenseCamera.open_twin(twin)
        assert "cannot stream" in one_line(e)


def test_missing_or_garbage_recording_is_one_line(tmp_path):
    with pytest.raises(CameraError) as e:
        RealSenseCamera.open_bag(tmp_path / "nothing.db3")
    assert "no recording at" in one_line(e)
    for name in ("garbage.bag", "garbage.db3"):
        (tmp_path / name).write_bytes(b"not a recording\n" * 64)
        with pytest.raises(CameraError) as e:
            RealSenseCamera.open_bag(tmp_path / name)
        assert "is not a RealSense recording" in one_line(e)


def test_grab_with_nothing_coming_times_out():
    twin = CameraTwin(lambda: scene())
    with RealSenseCamera.open_twin(twin) as cam:
        cam.grab()
        twin.unplug()
        t = time.monotonic()
        with pytest.raises(CameraError) as e:
            cam.grab(timeout_s=0.3)
        took = time.monotonic() - t
        assert "sent no frame for 0.3 s" in one_line(e) and 0.25 <= took < 1.0, took
        twin.plug()
        assert cam.grab().index == 1
    with pytest.raises(CameraError):
        cam.grab()   # closed


def test_default_twin_is_a_d435():
    twin = CameraTwin(lambda: scene())
    w, h, f, cx, cy = d435_intrinsics(640)
    assert twin.intrinsics == Intrinsics(w, h, f, f, cx, cy)
    with RealSenseCamera.open_twin(twin) as cam:
        assert (cam.intrinsics.width, cam.intrinsics.height) == (w, h)
        assert np.allclose([cam.intrinsics.fx, cam.intrinsics.cx, cam.intrinsics.cy], [f, cx, cy], atol=1e-4)


def test_open_device_without_a_camera():
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is attached")
    with pytest.raises(CameraError) as e:
        RealSenseCamera.open_device()
    assert one_line(e).startswith("no RealSense camera found: plug the D435 into a USB 3 port")


def test_without_pyrealsense2_the_error_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(CameraError) as e:
        RealSenseCamera.open_device()
    assert "pip install pyrealsense2" in one_line(e)
