"""The Piper arm's side of the CAN bus, simulated (no bpy, no hardware): for tests and the digital twin.

:class:`PiperTwin` answers on a python-can bus (``virtual`` by default: in-process, one channel name
per arm) as the arm's controller does, so piper_sdk's ``C_PiperInterface_V2`` (its reading thread,
encoding and parsing, unchanged) can drive it. Only the hardware is simulated:

- it decodes enable/disable (0x471), emergency stop/resume (0x150), MotionCtrl_2 (0x151: control
  mode, speed percent) and JointCtrl (0x155..0x157: two joints a frame, 0.001 degree), with
  piper_sdk's own CAN ids and its parser (which reads these control frames too);
- the joints follow the latest target with a first-order lag ``lag_s``, at most the joint velocity
  limit x the speed percent, only while enabled and in CAN control mode, never past JOINT_MIN/MAX
  (a target outside is clamped and the status reports 0x04 "target angle over a limit");
- at ``rate_hz`` (200) it sends the feedback piper_sdk reads: joint angles (0x2A5..0x2A7), arm status
  (0x2A1) and, every 4th tick, the drivers' low-speed frames (0x261..0x266, with the enable bit that
  ``GetArmEnableStatus``/``EnablePiper`` read). Optional seeded Gaussian read noise on the angles.

python-can and piper_sdk are imported in :meth:`start`, so importing this module needs neither.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from .piper import JOINT_MAX, JOINT_MIN, VELOCITY_LIMIT, from_sdk_units, to_sdk_units

LIMIT_FAULT = 0x04          # arm status: target angle over a limit
ESTOP = 0x01                # arm status: emergency stop
ENABLED_BIT = 1 << 6        # low-speed feedback foc_status: driver enabled
LOW_SPEED_EVERY = 4         # ticks between low-speed driver frames (50 Hz at 200 Hz)


class PiperTwin:
    """A simulated Piper controller on CAN channel ``channel``; ``start()`` / ``stop()`` or ``with``."""

    def __init__(self, channel: str, interface: str = "virtual", q0=None, lag_s: float = 0.05,
                 rate_hz: float = 200.0, noise_rad: float = 0.0, seed: int = 0):
        self.channel, self.interface = str(channel), interface
        self.lag_s, self.period, self.noise_rad = max(1e-4, float(lag_s)), 1.0 / float(rate_hz), float(noise_rad)
        q = np.zeros(6) if q0 is None else np.asarray(q0, np.float64).reshape(6)
        self._q = np.clip(q, JOINT_MIN, JOINT_MAX)
        self._target = self._q.copy()
        self._over = np.zeros(6, bool)          # the latest target of each joint was past a limit
        self._enabled = np.zeros(6, bool)
        self._ctrl_mode, self._move_mode, self._speed_pct = 0x00, 0x01, 0
        self._estop, self._fault = False, 0
        self.joint_frames = 0                   # JointCtrl frames received (tests: "nothing was sent")
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._cut = False
        self._thread = self._bus = None

    # ---------------------------------------------------------------- life cycle
    def start(self) -> "PiperTwin":
        import can
        from piper_sdk.piper_msgs.msg_v2 import CanIDPiper, PiperMessage
        from piper_sdk.protocol.protocol_v2 import C_PiperParserV2
        self._can, self._ids = can, CanIDPiper
        self._parser, self._msg = C_PiperParserV2(), PiperMessage()
        self._bus = can.interface.Bus(channel=self.channel, interface=self.interface)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"PiperTwin {self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> "PiperTwin":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---------------------------------------------------------------- what a test sees and does
    def true_joints(self) -> np.ndarray:
        """The simulated joint angles (rad, (6,)), without read noise."""
        with self._lock:
            return self._q.copy()

    def target(self) -> np.ndarray:
        """The latest commanded target (rad, clamped to the limits)."""
        with self._lock:
            return self._target.copy()

    @property
    def enabled(self) -> bool:
        with self._lock:
            return bool(self._enabled.all())

    def set_fault(self, code: int) -> None:
        """Latch an arm status fault (e.g. 7: collision); the joints hold. 0, or a resume, clears it."""
        with self._lock:
            self._fault = int(code)

    def cut_link(self) -> None:
        """Stop answering (a lost CAN link): nothing is sent, everything received is ignored."""
        self._cut = True

    def restore_link(self) -> None:
        self._cut = False

    # ---------------------------------------------------------------- the controller
    def _run(self) -> None:
        last = due = time.monotonic()
        tick = 0
        while not self._stop.is_set():
            while (m := self._bus.recv(0.0)) is not None:
                if not self._cut:
                    self._handle(m)
            now = time.monotonic()
            self._step(min(now - last, 0.05))
            last = now
            if not self._cut:
                self._send_feedback(tick)
            tick += 1
            due += self.period
            delay = due - time.monotonic()
            if delay < -self.period:            # fell behind (a busy machine): no burst of catch-up ticks
                due = time.monotonic()
            else:
                self._stop.wait(max(0.0, delay))

    def _handle(self, m) -> None:
        """One frame from the host, decoded per piper_sdk's protocol."""
        ids, i, d = self._ids, m.arbitration_id, m.data
        with self._lock:
            if i == ids.ARM_MOTOR_ENABLE_DISABLE_CONFIG.value:        # [motor 1..6 or 7 = all, 0x02 on / 0x01 off]
                sel = slice(0, 6) if d[0] in (7, 0xFF) else slice(d[0] - 1, d[0]) if 1 <= d[0] <= 6 else slice(0)
                self._enabled[sel] = d[1] == 0x02
            elif i == ids.ARM_MOTION_CTRL_1.value:                    # [0x01 emergency stop / 0x02 resume, ...]
                if d[0] == 0x01:
                    self._estop = True
                elif d[0] == 0x02:
                    self._estop, self._fault = False, 0
            elif i == ids.ARM_MOTION_CTRL_2.value:
                self._parser.DecodeMessage(m, self._msg)
                c = self._msg.arm_motion_ctrl_2
                self._ctrl_mode, self._move_mode = c.ctrl_mode, c.move_mode
                self._speed_pct = min(100, c.move_spd_rate_ctrl)
            else:
                pairs = (ids.ARM_JOINT_CTRL_12.value, ids.ARM_JOINT_CTRL_34.value, ids.ARM_JOINT_CTRL_56.value)
                if i in pairs:
                    self._parser.DecodeMessage(m, self._msg)
                    k = pairs.index(i)
                    j = self._msg.arm_joint_ctrl
                    ticks = [(j.joint_1, j.joint_2), (j.joint_3, j.joint_4), (j.joint_5, j.joint_6)][k]
                    self._set_target(2 * k, from_sdk_units(ticks))
                    self.joint_frames += 1

    def _set_target(self, j0: int, q) -> None:
        s = slice(j0, j0 + 2)
        self._over[s] = (q < JOINT_MIN[s] - 1e-9) | (q > JOINT_MAX[s] + 1e-9)
        self._target[s] = np.clip(q, JOINT_MIN[s], JOINT_MAX[s])

    def _step(self, dt: float) -> None:
        """Move the joints ``dt`` seconds toward the target: first-order lag, speed-limited."""
        with self._lock:
            if self._estop or self._fault or self._ctrl_mode != 0x01 or dt <= 0.0:
                return
            step = (self._target - self._q) * (1.0 - math.exp(-dt / self.lag_s))
            vmax = VELOCITY_LIMIT * (self._speed_pct / 100.0) * dt
            step = np.clip(step, -vmax, vmax) * self._enabled
            self._q = np.clip(self._q + step, JOINT_MIN, JOINT_MAX)

    def _status(self) -> int:
        if self._estop:
            return ESTOP
        if self._fault:
            return self._fault
        return LIMIT_FAULT if self._over.any() else 0x00

    def _send_feedback(self, tick: int) -> None:
        p = self._parser
        with self._lock:
            q, status, ctrl, mode = self._q.copy(), self._status(), self._ctrl_mode, self._move_mode
            moving = int(np.abs(self._target - self._q).max() > math.radians(0.01))
            err_bits = sum(1 << j for j in range(6) if self._over[j])      # bits 0..5: joint j+1 over its limit
            enabled = self._enabled.copy()
        if self.noise_rad > 0.0:
            q = q + self._rng.normal(0.0, self.noise_rad, 6)
        t = [int(v) for v in to_sdk_units(q)]
        ids = self._ids
        frames = [(ids.ARM_JOINT_FEEDBACK_12.value, p.ConvertToList_32bit(t[0]) + p.ConvertToList_32bit(t[1])),
                  (ids.ARM_JOINT_FEEDBACK_34.value, p.ConvertToList_32bit(t[2]) + p.ConvertToList_32bit(t[3])),
                  (ids.ARM_JOINT_FEEDBACK_56.value, p.ConvertToList_32bit(t[4]) + p.ConvertToList_32bit(t[5])),
                  (ids.ARM_STATUS_FEEDBACK.value, [ctrl, status, mode, 0, moving, 0]
                   + p.ConvertToList_16bit(err_bits, False))]
        if tick % LOW_SPEED_EVERY == 0:     # [voltage 0.1 V, driver temp, motor temp, foc status, bus current]
            base = ids.ARM_INFO_LOW_SPD_FEEDBACK_1.value
            frames += [(base + j, p.ConvertToList_16bit(240, False) + p.ConvertToList_16bit(30) + [30]
                        + [ENABLED_BIT if enabled[j] else 0] + p.ConvertToList_16bit(0, False)) for j in range(6)]
        for arb, data in frames:
            self._bus.send(self._can.Message(arbitration_id=arb, data=data, is_extended_id=False))
