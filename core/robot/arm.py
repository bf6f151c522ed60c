"""The live AgileX Piper arm through piper_sdk (no bpy): connect, enable, stream a planned move,
settle at a view, hold, and the joint feedback (with a history to interpolate frames grabbed while
moving).

Angles are radians here and integers of 0.001 degree on the wire (:func:`piper.to_sdk_units`).
Feedback timestamps are ``time.monotonic()`` seconds (piper_sdk stamps frames with the CAN frame's
wall-clock time; we shift them by ``time.time() - time.monotonic()`` when read).

piper_sdk and python-can are imported in :meth:`PiperArm.connect`, so this module imports without
them. Tests drive the real SDK against :class:`twin_arm.PiperTwin` on python-can's ``virtual`` bus.
"""
from __future__ import annotations

from collections import deque
import math
import threading
import time
import warnings

import numpy as np

from .piper import JOINT_MAX, JOINT_MIN, SDK_ANGLE_UNIT, to_sdk_units
from .piper_replay import FAULTS

# the integer targets a JointCtrl may carry: rounding to 0.001 degree never steps past a limit
TICK_MIN = np.ceil(JOINT_MIN / SDK_ANGLE_UNIT - 1e-9).astype(np.int64)
TICK_MAX = np.floor(JOINT_MAX / SDK_ANGLE_UNIT + 1e-9).astype(np.int64)
CAN_CONTROL, MOVE_J = 0x01, 0x01           # MotionCtrl_2: CAN command mode, joint moves
SET_GAP_S = 1e-3                           # the 3 joint frames of one feedback set arrive within this


class ArmError(RuntimeError):
    """The arm or its CAN link failed: one line saying what happened and what to do."""


def _deg(x) -> float:
    return math.degrees(float(x))


class PiperArm:
    """One Piper on CAN port ``can_name``. ``speed`` (0..1] is the arm's speed percentage / 100;
    ``timeout_s`` is how old the joint feedback may get before the link counts as lost; ``settle``
    waits until the arm is within ``settle_tol_rad`` of its target and still for ``settle_s``."""

    def __init__(self, can_name: str = "can0", bustype: str = "socketcan", speed: float = 0.5,
                 rate_hz: float = 200.0, settle_tol_rad: float = math.radians(0.1), settle_s: float = 0.1,
                 timeout_s: float = 0.5, history_len: int = 4000):
        if not 0.0 < float(speed) <= 1.0:
            raise ValueError(f"speed is a fraction of the arm's, in (0, 1], not {speed!r}")
        if not float(rate_hz) > 0.0:
            raise ValueError(f"rate_hz must be positive, not {rate_hz!r}")
        self.can_name, self.bustype = str(can_name), str(bustype)
        self.speed, self.rate_hz = float(speed), float(rate_hz)
        self.settle_tol_rad, self.settle_s, self.timeout_s = float(settle_tol_rad), float(settle_s), float(timeout_s)
        self._piper = None
        self._history: deque = deque(maxlen=int(history_len))
        self._lock = threading.Lock()         # the history: a path's move streams from a worker thread
        self._abort = threading.Event()       # stops a follow() in flight (close, or the scan stopping)

    @property
    def speed_pct(self) -> int:
        return int(min(100, max(1, round(self.speed * 100))))

    @property
    def sdk(self):
        """The piper_sdk ``C_PiperInterface_V2`` (ArmError when not connected)."""
        if self._piper is None:
            raise ArmError("the arm is not connected: call connect() first")
        return self._piper

    # ---------------------------------------------------------------- the link
    def _bring_up_hint(self) -> str:
        return (f"bring it up first (sudo ip link set {self.can_name} up type can bitrate 1000000, or "
                f"piper_sdk's can_activate.sh {self.can_name} 1000000) and check the USB-CAN adapter")

    def _open(self):
        """piper_sdk's interface on our bus. The SDK hard-codes bustype "socketcan" only when it
        creates its bus itself (can_auto_init=True); with can_auto_init=False its public
        ``CreateCanBus(name, bustype=...)`` builds its own C_STD_CAN on any python-can interface, so
        "virtual" (the in-process twin) goes through the SDK's unchanged code. judge_flag (the
        /sys/class/net check) only makes sense for socketcan."""
        try:
            from piper_sdk import C_PiperInterface_V2, LogLevel
        except ImportError as e:
            raise ArmError(f"piper_sdk is not installed ({e}): pip install piper_sdk python-can") from None
        try:
            # the SDK's own log lines would repeat our one-line errors: keep them to its critical ones
            piper = C_PiperInterface_V2(self.can_name, judge_flag=False, can_auto_init=False,
                                        logger_level=LogLevel.CRITICAL)
            with warnings.catch_warnings():     # the SDK passes python-can's deprecated 'bustype='
                warnings.simplefilter("ignore", DeprecationWarning)
                piper.CreateCanBus(self.can_name, bustype=self.bustype, judge_flag=self.bustype == "socketcan")
        except Exception as e:
            cause = e.__context__ or e
            raise ArmError(f"cannot open CAN port {self.can_name!r} ({cause}): {self._bring_up_hint()}") from None
        port = piper.GetCanBus()
        if port is None or port.recv_bus is None:
            raise ArmError(f"cannot open CAN port {self.can_name!r} ({self.bustype}): {self._bring_up_hint()}")
        if self.bustype == "virtual" and port.send_bus is not port.recv_bus:
            # one bus for both ways, as the SDK itself does on Windows/macOS: its separate send bus
            # is never read, and a virtual bus queues every frame for it without bound
            port.send_bus.shutdown()
            port.send_bus = port.recv_bus
        return piper

    def connect(self, timeout: float = 2.0) -> "PiperArm":
        """Open the CAN port, start piper_sdk's reading thread and wait for joint feedback."""
        if self._piper is not None:
            return self
        piper = self._open()
        piper.ConnectPort()
        self._piper = piper
        end = time.monotonic() + timeout
        while not self._fresh(piper.GetArmJointMsgs().time_stamp):
            if time.monotonic() > end:
                self.close()
                raise ArmError(f"no joint feedback from the arm on CAN port {self.can_name!r} within {timeout:g} s: "
                               f"is it powered, and on this port?")
            time.sleep(0.01)
        return self

    def _fresh(self, wall_stamp: float) -> bool:
        return wall_stamp != 0 and time.time() - wall_stamp <= self.timeout_s

    def enable(self, timeout: float = 5.0) -> None:
        """EnableArm(7) until every joint driver reports enabled."""
        piper, end = self.sdk, time.monotonic() + timeout
        while not piper.EnablePiper():          # reads the drivers' enable bits, then sends EnableArm(7)
            if time.monotonic() > end:
                off = [j + 1 for j, on in enumerate(piper.GetArmEnableStatus()) if not on]
                raise ArmError(f"the arm did not enable within {timeout:g} s (joints {off} still off): check its "
                               f"power and emergency stop, and that nothing else drives it (teach mode, another program)")
            time.sleep(0.01)

    def abort(self) -> None:
        """End a follow() streaming in another thread at its next sample (the arm holds there)."""
        self._abort.set()

    def close(self) -> None:
        """Stop reading the port. The arm stays enabled and holds its last target (disabling drops it)."""
        self._abort.set()
        piper, self._piper = self._piper, None
        if piper is None:
            return
        try:
            piper.DisconnectPort()
        except Exception:
            pass
        # DisconnectPort leaves the SDK's 20 Hz CAN monitor and 10 Hz FPS threads running; stop them
        stop = getattr(piper, "_C_PiperInterface_V2__can_monitor_stop_event", None)
        if stop is not None:
            stop.set()
        fps = getattr(piper, "_C_PiperInterface_V2__fps_counter", None)
        if fps is not None and hasattr(fps, "stop"):
            fps.stop()

    def __enter__(self) -> "PiperArm":
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- feedback
    def joints(self) -> tuple[np.ndarray, float]:
        """The latest joint feedback (rad, (6,)) and its time (monotonic s); recorded in the history."""
        js = self.sdk.GetArmJointMsgs()
        s = js.joint_state
        q = np.array([s.joint_1, s.joint_2, s.joint_3, s.joint_4, s.joint_5, s.joint_6], np.float64) * SDK_ANGLE_UNIT
        wall, now_wall, now = js.time_stamp, time.time(), time.monotonic()
        age = now_wall - wall
        if wall == 0 or age > self.timeout_s:
            since = "yet" if wall == 0 else f"for {age:.1f} s"
            raise ArmError(f"the arm stopped answering on CAN port {self.can_name!r} (no joint feedback {since}): "
                           f"check the cable and power, then resume the scan with auto3r scan --resume OUT")
        t = now - age
        with self._lock:
            if self._history and t - self._history[-1][0] < SET_GAP_S:
                if t > self._history[-1][0]:        # the same 3-frame set, completed since: keep the newest
                    self._history[-1] = (t, q)
            else:
                self._history.append((t, q))
        return q, t

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """The recorded feedback: times (N,) monotonic s, increasing, and joints (N, 6) rad."""
        with self._lock:
            h = list(self._history)
        if not h:
            return np.zeros(0), np.zeros((0, 6))
        return np.array([e[0] for e in h]), np.array([e[1] for e in h])

    def joints_at(self, t: float) -> np.ndarray:
        """The joints at monotonic time ``t``, interpolated linearly between recorded feedback."""
        ts, qs = self.history()
        slack = 2.0 / self.rate_hz
        if len(ts) == 0 or not ts[0] - slack <= t <= ts[-1] + slack:
            span = f"{ts[0]:.3f} .. {ts[-1]:.3f} s" if len(ts) else "nothing yet"
            raise ArmError(f"no joint feedback recorded at t = {t:.3f} s (the history holds {span}): "
                           f"grab frames while the arm is followed or settled")
        return np.array([np.interp(t, ts, qs[:, j]) for j in range(6)])

    def check(self) -> None:
        """ArmError if the arm reports a fault (its status frame, named as the replay script does)."""
        code = int(self.sdk.GetArmStatus().arm_status.arm_status)
        if code in FAULTS:
            raise ArmError(f"the arm reports {FAULTS[code]} (status 0x{code:02X}): stopped; clear it (teach pendant "
                           f"or piper_sdk's reset), then resume the scan with auto3r scan --resume OUT")

    # ---------------------------------------------------------------- motion
    @staticmethod
    def _checked(samples) -> np.ndarray:
        """(N, 6) rad, every sample finite and within JOINT_MIN/MAX; ArmError naming the first that is not."""
        q = np.asarray(samples, np.float64)
        q = q.reshape(1, 6) if q.shape == (6,) else q
        if q.ndim != 2 or q.shape[1] != 6 or len(q) == 0:
            raise ArmError(f"joint samples must be (N, 6) radians, not shape {np.shape(samples)}: nothing was sent")
        bad = ~np.isfinite(q) | (q < JOINT_MIN - 1e-9) | (q > JOINT_MAX + 1e-9)
        if bad.any():
            i, j = map(int, np.argwhere(bad)[0])
            raise ArmError(f"sample {i} puts joint {j + 1} at {_deg(q[i, j]):.2f} deg, outside its range "
                           f"{_deg(JOINT_MIN[j]):.2f} .. {_deg(JOINT_MAX[j]):.2f} deg: nothing was sent (re-plan the "
                           f"move within the Piper's limits)")
        return q

    def _send(self, q) -> None:
        piper = self.sdk
        ticks = np.clip(to_sdk_units(q), TICK_MIN, TICK_MAX)
        piper.MotionCtrl_2(CAN_CONTROL, MOVE_J, self.speed_pct, 0x00)
        piper.JointCtrl(*(int(v) for v in ticks))

    def follow(self, samples, dt: float, clock=time.monotonic, sleep=time.sleep) -> tuple[np.ndarray, float]:
        """Stream planned joint samples ((N, 6) rad, one every ``dt`` s) with MotionCtrl_2 + JointCtrl.
        Every sample is checked against the limits before the first is sent. A stalled loop slows the
        stream down rather than sending a burst. Returns the last feedback (joints, time)."""
        q = self._checked(samples)
        if not float(dt) > 0.0:
            raise ArmError(f"the sample period dt must be positive, not {dt!r}: nothing was sent")
        _ = self.sdk                            # ArmError when not connected
        self._abort.clear()
        t0 = clock()
        for i, row in enumerate(q):
            if self._abort.is_set():
                return self.hold()
            due, now = t0 + i * dt, clock()
            if now < due:
                sleep(due - now)
            elif now > due + dt:
                t0 += now - due
            self._send(row)
            self.joints()
            self.check()
        return self.joints()

    def settle(self, target, tol_rad: float | None = None, timeout: float = 10.0) -> tuple[np.ndarray, float]:
        """Keep commanding ``target`` until the feedback has stayed within ``tol_rad`` of it for
        ``settle_s`` and stopped moving; returns the joints reached (the mean over that window, which
        averages read noise) and the last feedback time. ArmError on a fault or after ``timeout`` s."""
        target = self._checked(target)[0]
        tol = self.settle_tol_rad if tol_rad is None else float(tol_rad)
        end, window, err = time.monotonic() + timeout, deque(), float("inf")
        while True:
            self._send(target)
            q, t = self.joints()
            self.check()
            err = float(np.abs(q - target).max())
            if err > tol:
                window.clear()
            elif not window or t > window[-1][0]:
                window.append((t, q))
                while len(window) > 2 and window[1][0] <= t - self.settle_s:
                    window.popleft()
                if window[0][0] <= t - self.settle_s and self._still(window, tol):
                    return np.mean([w[1] for w in window], axis=0), t
            if time.monotonic() > end:
                raise ArmError(self._settle_failure(err, tol, timeout))
            time.sleep(1.0 / self.rate_hz)

    @staticmethod
    def _still(window, tol: float) -> bool:
        """No drift over the window: its two halves' means agree within tol / 4 (robust to read noise)."""
        qs = np.array([w[1] for w in window])
        h = len(qs) // 2
        return h > 0 and float(np.abs(qs[:h].mean(axis=0) - qs[h:].mean(axis=0)).max()) <= tol / 4

    def _settle_failure(self, err: float, tol: float, timeout: float) -> str:
        off = [j + 1 for j, on in enumerate(self.sdk.GetArmEnableStatus()) if not on]
        why = (f"joints {off} are not enabled: call enable() first" if off else
               "check that nothing blocks it and that its speed is not too low")
        return (f"the arm did not settle at its target within {timeout:g} s ({_deg(err):.2f} deg off, tolerance "
                f"{_deg(tol):.2f} deg): {why}")

    def hold(self) -> tuple[np.ndarray, float]:
        """Command the current feedback joints: the arm stops where it is (e.g. on Ctrl-C)."""
        q, t = self.joints()
        self._send(np.clip(q, JOINT_MIN, JOINT_MAX))
        return q, t
