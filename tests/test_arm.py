"""The live Piper driver through the real piper_sdk (C_PiperInterface_V2, its reading thread, encoding
and parsing) against PiperTwin, a simulated arm controller on python-can's in-process virtual bus."""
from __future__ import annotations

import math
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

pytest.importorskip("piper_sdk")
pytest.importorskip("can")

from auto3r.core.robot.arm import ArmError, PiperArm                      # noqa: E402
from auto3r.core.robot.piper import JOINT_MAX, JOINT_MIN, SDK_ANGLE_UNIT, VELOCITY_LIMIT, to_sdk_units  # noqa: E402
from auto3r.core.robot.planning import Segment, limits                     # noqa: E402
from auto3r.core.robot.twin_arm import PiperTwin                           # noqa: E402

Q0 = np.array([0.1, 0.5, -0.5, 0.0, 1.0, 0.0])
DQ = np.array([0.3, 0.2, -0.2, 0.15, -0.1, 0.25])
DT = 0.005


@pytest.fixture
def rig():
    """rig(speed=..., **twin options) -> (twin, arm) on a fresh virtual channel; both closed after."""
    made = []

    def make(speed=0.5, **twin_kw):
        name = f"auto3r-{uuid.uuid4().hex[:10]}"
        twin = PiperTwin(name, q0=twin_kw.pop("q0", Q0), **twin_kw).start()
        arm = PiperArm(name, bustype="virtual", speed=speed)
        made.append((twin, arm))
        return twin, arm

    yield make
    for twin, arm in made:
        arm.close()
        twin.stop()


def planned(q0, q1, speed=0.5):
    seg = Segment.between(q0, q1, *limits(speed))
    return seg.joints(np.arange(0.0, seg.duration + DT, DT)), seg.duration


def off_line(q, a, b) -> float:
    """Distance (rad) of joint vector q from the straight joint-space segment a..b."""
    d = b - a
    s = np.clip(np.dot(q - a, d) / np.dot(d, d), 0.0, 1.0)
    return float(np.linalg.norm(q - (a + s * d)))


def test_connect_enable_and_read_feedback(rig):
    twin, arm = rig()
    arm.connect()
    q, t = arm.joints()
    assert np.abs(q - Q0).max() <= SDK_ANGLE_UNIT
    assert 0.0 <= time.monotonic() - t < 0.1
    assert not twin.enabled and not any(arm.sdk.GetArmEnableStatus())
    arm.enable(timeout=2.0)
    assert twin.enabled and all(arm.sdk.GetArmEnableStatus())
    assert arm.sdk.GetArmStatus().arm_status.arm_status == 0
    arm.check()


def test_follow_a_planned_move_then_settle(rig):
    twin, arm = rig()
    arm.connect()
    arm.enable()
    q1 = Q0 + DQ
    samples, duration = planned(Q0, q1)
    t0 = time.monotonic()
    arm.follow(samples, DT)
    assert duration - 0.02 < time.monotonic() - t0 < 2 * duration + 0.3  # in real time (slower on a busy machine)
    time.sleep(0.02)
    assert twin.joint_frames == 3 * len(samples)                         # three JointCtrl frames a sample
    ts, qs = arm.history()
    moving = qs[ts >= t0]
    assert len(moving) > 0.5 * duration / DT                             # feedback recorded while following
    # every joint followed the straight plan together (a mixed-up joint or frame would leave the line)
    assert max(off_line(q, Q0, q1) for q in moving) < 0.01
    assert np.abs(moving[len(moving) // 2] - Q0).max() > 0.05            # it really moved
    q, t = arm.settle(q1)
    assert np.abs(q - q1).max() <= arm.settle_tol_rad
    assert np.abs(twin.true_joints() - q1).max() <= arm.settle_tol_rad
    assert np.abs(arm.joints()[0] - twin.true_joints()).max() <= 2 * SDK_ANGLE_UNIT


def test_joints_at_interpolates_the_recorded_feedback(rig):
    twin, arm = rig()
    with pytest.raises(ArmError, match="no joint feedback recorded"):
        arm.joints_at(time.monotonic())
    arm.connect()
    arm.enable()
    samples, _ = planned(Q0, Q0 + DQ)
    arm.follow(samples, DT)
    ts, qs = arm.history()
    assert np.all(np.diff(ts) > 0)
    k = int(np.argmax(np.abs(np.diff(qs, axis=0)).max(axis=1)))          # the biggest step between samples
    assert np.abs(qs[k + 1] - qs[k]).max() > 1e-3
    for f in (0.0, 0.25, 0.5, 1.0):
        t = ts[k] + f * (ts[k + 1] - ts[k])
        np.testing.assert_allclose(arm.joints_at(t), qs[k] + f * (qs[k + 1] - qs[k]), atol=1e-12)
    with pytest.raises(ArmError, match="no joint feedback recorded at t"):
        arm.joints_at(ts[-1] + 1.0)


def test_a_move_streamed_from_a_thread_is_posed_at_any_moment_and_aborts(rig):
    """Path mode's use: follow() on a worker thread while another samples the true joints at
    moments of its own; joints_at() of those moments is close to the truth;
    abort() ends the stream early, the arm holding where it is."""
    import threading
    twin, arm = rig()
    arm.connect()
    arm.enable()
    samples, _ = planned(Q0, Q0 + DQ)
    worker = threading.Thread(target=arm.follow, args=(samples, DT))
    worker.start()
    truth = []
    while worker.is_alive():
        time.sleep(0.013)
        truth.append((time.monotonic(), twin.true_joints()))
        arm.joints()                        # as the path's poller does
    worker.join()
    # within what the arm covers in 40 ms (8 feedback periods: the SDK's reading thread lags on
    # a loaded 2-core machine; typically within 2), against 0.5 rad travelled
    speed = np.abs(np.diff(samples, axis=0)).max() / DT                   # rad/s at most
    for t, q in truth[1:-1]:
        assert np.abs(arm.joints_at(t) - q).max() < 0.04 * speed
    worker = threading.Thread(target=arm.follow, args=(samples[::-1], DT))
    worker.start()
    time.sleep(0.3 * len(samples) * DT)
    arm.abort()
    worker.join(2.0)
    assert not worker.is_alive()
    q_stop = arm.joints()[0]
    time.sleep(0.3)
    assert np.abs(arm.joints()[0] - q_stop).max() < np.radians(0.5)       # held, not at the end
    assert np.abs(q_stop - samples[0]).max() > np.radians(1.0)


def test_samples_outside_the_limits_are_refused_before_anything_is_sent(rig):
    twin, arm = rig()
    arm.connect()
    arm.enable()
    samples, _ = planned(Q0, Q0 + DQ)
    bad = samples.copy()
    k = len(bad) // 2
    bad[k, 2] = 0.05                                                      # joint 3 stops at 0 rad
    with pytest.raises(ArmError, match=rf"sample {k} puts joint 3 at 2\.86 deg, outside .*nothing was sent"):
        arm.follow(bad, DT)
    bad[k, 2] = np.nan
    with pytest.raises(ArmError, match=rf"sample {k} puts joint 3"):
        arm.follow(bad, DT)
    with pytest.raises(ArmError, match="joint 1 .*nothing was sent"):
        arm.settle(JOINT_MAX + 0.1)
    time.sleep(0.1)
    assert twin.joint_frames == 0
    assert np.array_equal(twin.true_joints(), Q0)


def test_a_lost_link_is_an_error_within_the_timeout(rig):
    twin, arm = rig()
    arm.connect()
    arm.enable()
    samples, _ = planned(Q0, Q0 + DQ)
    calls = []

    def sleep(s):
        calls.append(s)
        if len(calls) == 20:
            twin.cut_link()
            calls.append(time.monotonic())
        time.sleep(s)

    with pytest.raises(ArmError) as e:
        arm.follow(samples, DT, sleep=sleep)
    assert time.monotonic() - calls[20] < arm.timeout_s + 0.3
    msg = str(e.value)
    assert f"stopped answering on CAN port {arm.can_name!r}" in msg and "check the cable and power" in msg
    assert "auto3r scan --resume" in msg and "\n" not in msg
    with pytest.raises(ArmError, match="stopped answering"):
        arm.joints()


def test_a_fault_the_arm_reports_is_an_error_naming_it(rig):
    twin, arm = rig()
    arm.connect()
    arm.enable()
    twin.set_fault(7)
    with pytest.raises(ArmError, match=r"the arm reports collision \(status 0x07\)"):
        arm.settle(Q0 + DQ)
    assert np.array_equal(twin.true_joints(), Q0)                          # a faulted arm holds
    twin.set_fault(0)
    time.sleep(0.05)                              # the next status frames say so
    arm.settle(Q0)
    # the twin's own limit check, straight through the SDK (the driver never sends such a target):
    # clamped at joint 5's limit, and the status says so
    ticks = [int(v) for v in to_sdk_units(Q0)]
    ticks[4] = int(round(math.degrees(JOINT_MAX[4] + 0.2) * 1000))
    arm.sdk.MotionCtrl_2(0x01, 0x01, 50, 0x00)
    arm.sdk.JointCtrl(*ticks)
    time.sleep(0.4)
    assert abs(twin.true_joints()[4] - JOINT_MAX[4]) < 1e-3 and twin.true_joints()[4] <= JOINT_MAX[4]
    status = arm.sdk.GetArmStatus().arm_status
    assert status.arm_status == 0x04 and status.err_code == 1 << 4
    with pytest.raises(ArmError, match="target angle over a limit"):
        arm.check()


def test_hold_stops_the_arm_where_it_is(rig):
    twin, arm = rig()
    arm.connect()
    arm.enable()
    q1 = Q0 + 3 * DQ
    samples, duration = planned(Q0, q1)
    assert duration > 1.0
    start = time.monotonic()

    def clock():                                  # Ctrl-C half a second into the move
        now = time.monotonic()
        if now > start + 0.5:
            raise KeyboardInterrupt
        return now

    with pytest.raises(KeyboardInterrupt):
        arm.follow(samples, DT, clock=clock)
    sent = twin.target()
    q_hold, _ = arm.hold()
    time.sleep(0.4)
    still = twin.true_joints()
    assert np.abs(twin.target() - q_hold).max() <= SDK_ANGLE_UNIT
    assert np.abs(still - q_hold).max() < 1e-3
    assert np.abs(sent - q_hold).max() > 0.01     # without the hold it would have gone on to the last sample
    assert np.abs(still - q1).max() > 0.3
    time.sleep(0.1)
    assert np.abs(twin.true_joints() - still).max() < 1e-5


def test_a_disabled_arm_does_not_move(rig):
    twin, arm = rig()
    arm.connect()
    with pytest.raises(ArmError, match=r"did not settle .* joints \[1, 2, 3, 4, 5, 6\] are not enabled"):
        arm.settle(Q0 + DQ, timeout=0.3)
    assert twin.joint_frames > 0 and np.array_equal(twin.true_joints(), Q0)


def test_the_twin_keeps_to_the_speed_percent(rig):
    twin, arm = rig(speed=0.2)
    arm.connect()
    arm.enable()
    step = np.array([0.3, 0, 0, 0, 0, 0])
    t0 = time.monotonic()
    arm.settle(Q0 + step, timeout=3.0)
    vmax = VELOCITY_LIMIT[0] * 0.2
    assert time.monotonic() - t0 > 0.3 / vmax
    ts, qs = arm.history()
    sel = ts >= t0
    t, q = ts[sel], qs[sel, 0]
    k = 20                                        # over 20 feedback samples (~0.1 s): little timing jitter
    v = (q[k:] - q[:-k]) / (t[k:] - t[:-k])
    assert 0.85 * vmax < v.max() < 1.15 * vmax


def test_read_noise_is_seeded_gaussian_and_settle_averages_it(rig):
    twin, arm = rig(noise_rad=0.002, seed=3)
    arm.connect()
    arm.enable()
    reads = []
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        reads.append(arm.joints()[0] - twin.true_joints())
        time.sleep(0.005)
    assert 0.0012 < np.std(reads) < 0.003
    target = Q0 + DQ
    q, _ = arm.settle(target, tol_rad=0.012, timeout=5.0)
    assert np.abs(q - target).max() <= 0.012
    time.sleep(0.3)                               # at rest now: the window mean is far better than one read
    q, _ = arm.settle(target, tol_rad=0.012, timeout=5.0)
    assert np.abs(q - twin.true_joints()).max() < 0.002


def test_connect_failures_say_what_to_do(rig, monkeypatch):
    with pytest.raises(ArmError, match="not connected: call connect"):
        PiperArm("auto3r-nowhere", bustype="virtual").joints()
    with pytest.raises(ArmError, match=r"cannot open CAN port 'auto3rnocan9'.*sudo ip link set auto3rnocan9 up"):
        PiperArm("auto3rnocan9").connect()
    t0 = time.monotonic()
    with pytest.raises(ArmError, match=r"no joint feedback from the arm on CAN port .* within 0.3 s"):
        PiperArm(f"auto3r-{uuid.uuid4().hex[:10]}", bustype="virtual").connect(timeout=0.3)
    assert time.monotonic() - t0 < 1.0
    monkeypatch.setitem(sys.modules, "piper_sdk", None)
    with pytest.raises(ArmError, match="pip install piper_sdk python-can"):
        PiperArm("can0").connect()


def test_the_modules_import_without_piper_sdk_or_python_can():
    code = ("import sys; sys.modules['piper_sdk'] = None; sys.modules['can'] = None\n"
            "import auto3r.core.robot.arm, auto3r.core.robot.twin_arm\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_limits_are_respected_at_the_edge(rig):
    """A target exactly at a limit is fine (rounding to 0.001 degree never steps past it)."""
    twin, arm = rig()
    arm.connect()
    arm.enable()
    edge = Q0.copy()
    edge[2] = JOINT_MAX[2]
    edge[4] = JOINT_MAX[4]
    arm.settle(edge, timeout=3.0)
    assert arm.sdk.GetArmStatus().arm_status.arm_status == 0
    assert np.all(twin.true_joints() <= JOINT_MAX) and np.all(twin.true_joints() >= JOINT_MIN)
