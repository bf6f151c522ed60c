#!/usr/bin/env python3
"""Replay an Auto3R scan on an AgileX Piper arm (standalone: Python 3.8+, piper_sdk, python-can).

    python replay_piper.py trajectory.json --dry-run      # check everything, send nothing
    python replay_piper.py trajectory.json --speed 30     # run it on the arm (CAN port can0)

The dry run checks every sample against the file's joint, velocity and acceleration limits and,
at every capture, the wrist camera's pose from piper_sdk's own forward kinematics and the
file's camera mount against the pose the scan planned. A real run does the same checks first
and sends nothing if any fails; then it enables the arm, moves it slowly to the first sample,
and streams the samples (interpolated to --rate Hz) with MotionCtrl_2 + JointCtrl. A capture is
where the wrist camera should take its picture: each is printed as the arm reaches it.
Ctrl-C stops the stream; the arm holds its last pose and stays enabled.

Exit status: 0 fine, 1 the trajectory fails a check (one line per problem), 2 not a trajectory
file, 3 piper_sdk missing or the arm/CAN failed, 130 stopped with Ctrl-C.
"""
import argparse
import json
import math
import sys
import time

FORMAT = "auto3r-piper-trajectory"
VERSION = 1
MAX_PROBLEMS = 8
FAULTS = {1: "emergency stop", 4: "target angle over a limit", 5: "joint communication error",
          6: "joint brake not released", 7: "collision", 9: "joint state abnormal", 10: "other fault",
          14: "controller over temperature", 15: "brake resistor over temperature"}


class BadFile(Exception):
    """Not an Auto3R Piper trajectory (exit 2)."""


class ArmError(Exception):
    """piper_sdk or the arm failed (exit 3)."""


# ---------------------------------------------------------------- the file

def _ints(v, n, what):
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
        raise BadFile(f"{what} must be a list of {n} integers")
    return v


def _num(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BadFile(f"{what} must be a finite number")
    return float(v)


def _matrix(v, what):
    if not isinstance(v, list) or len(v) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in v):
        raise BadFile(f"{what} must be a 4x4 matrix")
    return [[_num(x, what) for x in r] for r in v]


def load(path):
    """The trajectory document, its structure checked; BadFile with one line otherwise."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise BadFile("no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BadFile(f"cannot read it ({e})") from None
    except ValueError as e:
        raise BadFile(f"not JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BadFile(f"its format is not {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise BadFile(f"version {doc.get('version')!r}; this script reads version {VERSION}")
    try:
        dt = _num(doc["dt"], "dt")
        if dt <= 0:
            raise BadFile("dt must be positive")
        lim = doc["limits"]
        for k in ("joint_min", "joint_max", "velocity", "acceleration"):
            _ints(lim[k], 6, f"limits.{k}")
        q = doc["samples"]["joints"]
        t = doc["samples"]["t"]
        if not isinstance(q, list) or not q or not isinstance(t, list) or len(t) != len(q):
            raise BadFile("samples.joints and samples.t must be lists of one length, at least one sample")
        for i, row in enumerate(q):
            _ints(row, 6, f"samples.joints[{i}]")
        for i, ti in enumerate(t):
            if abs(_num(ti, f"samples.t[{i}]") - i * dt) > 1e-6:
                raise BadFile(f"samples.t[{i}] = {ti} is not {i} * dt")
        if doc.get("kinematics", {}).get("dh_is_offset", 1) not in (0, 1):
            raise BadFile("kinematics.dh_is_offset must be 0 or 1")
        m = doc["mount"]
        for k in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"):
            _num(m[k], f"mount.{k}")
        if not isinstance(doc["captures"], list):
            raise BadFile("captures must be a list")
        for i, c in enumerate(doc["captures"]):
            what = f"captures[{i}]"
            if not isinstance(c["name"], str) or not isinstance(c["sample"], int):
                raise BadFile(f"{what} needs a name (text) and a sample (integer)")
            _num(c["time"], f"{what}.time")
            _ints(c["joints"], 6, f"{what}.joints")
            _matrix(c["camera_base_mm"]["matrix"], f"{what}.camera_base_mm.matrix")
            for k in ("position", "rpy_deg"):
                v = c["camera_base_mm"][k]
                if not isinstance(v, list) or len(v) != 3:
                    raise BadFile(f"{what}.camera_base_mm.{k} must be 3 numbers")
                [_num(x, f"{what}.camera_base_mm.{k}") for x in v]
    except (KeyError, TypeError, AttributeError) as e:
        raise BadFile(f"missing or malformed field {e}") from None
    return doc


# ---------------------------------------------------------------- kinematics (lists, no numpy)

def _matmul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def _rpy_matrix(roll, pitch, yaw, xyz=(0.0, 0.0, 0.0)):
    """4x4 from degrees with R = Rz(yaw) Ry(pitch) Rx(roll), as piper_sdk."""
    r, p, y = (math.radians(a) for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, xyz[0]],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, xyz[1]],
            [-sp, cp * sr, cp * cr, xyz[2]],
            [0.0, 0.0, 0.0, 1.0]]


def _dh_chain(fk, q):
    """The flange from the SDK's own modified-DH table (fk._a/_alpha/_theta/_d), mm."""
    T = [[float(i == j) for j in range(4)] for i in range(4)]
    for i in range(6):
        al, a, th, d = fk._alpha[i], fk._a[i], q[i] + fk._theta[i], fk._d[i]
        ca, sa, ct, st = math.cos(al), math.sin(al), math.cos(th), math.sin(th)
        T = _matmul(T, [[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d],
                        [0.0, 0.0, 0.0, 1.0]])
    return T


def flange_mm(fk, q_rad):
    """The flange pose (4x4, mm) from piper_sdk's CalFK. Within 1 degree of pitch +-90 CalFK
    reports pitch = +-90 exactly (its singular branch, up to 0.8 deg off), so there the rotation
    comes from the same SDK's DH table."""
    x, y, z, roll, pitch, yaw = fk.CalFK(list(q_rad))[-1]
    if abs(abs(pitch) - 90.0) > 1.0:
        return _rpy_matrix(roll, pitch, yaw, (x, y, z))
    T = _dh_chain(fk, q_rad)
    if max(abs(T[0][3] - x), abs(T[1][3] - y), abs(T[2][3] - z)) > 1e-6:
        raise ArmError("piper_sdk's CalFK disagrees with its own DH table")
    return T


def _rotation_error_deg(A, B):
    """The angle between two rotations (of 4x4s), robust for small angles."""
    f = math.sqrt(sum((A[i][j] - B[i][j]) ** 2 for i in range(3) for j in range(3)))
    return math.degrees(2.0 * math.asin(min(1.0, f / (2.0 * math.sqrt(2.0)))))


# ---------------------------------------------------------------- the checks

def check(doc, tol_mm, tol_deg, fk):
    """(problems, report): problems are readable lines; report holds the peaks and worst errors."""
    dt = float(doc["dt"])
    q = doc["samples"]["joints"]
    lim = doc["limits"]
    lo, hi, vmax, amax = lim["joint_min"], lim["joint_max"], lim["velocity"], lim["acceleration"]
    vtol, atol = 1.0 / dt + 1.0, 2.0 / dt ** 2 + 1.0     # +-0.5 of a 0.001-degree step at every sample
    problems = []
    peak_v, peak_a = [0.0] * 6, [0.0] * 6
    used = [[min(r[j] for r in q), max(r[j] for r in q)] for j in range(6)]

    def at(i):
        return f"sample {i} (t = {i * dt:.3f} s)"

    for i, row in enumerate(q):
        for j in range(6):
            if not lo[j] <= row[j] <= hi[j]:
                problems.append(f"{at(i)}: joint {j + 1} at {row[j] / 1000:.3f} deg is outside its range "
                                f"{lo[j] / 1000:.3f} .. {hi[j] / 1000:.3f} deg")
            if i > 0:
                v = (row[j] - q[i - 1][j]) / dt
                peak_v[j] = max(peak_v[j], abs(v) / vmax[j])
                if abs(v) > vmax[j] + vtol:
                    problems.append(f"{at(i)}: joint {j + 1} moves at {abs(v) / 1000:.1f} deg/s from sample "
                                    f"{i - 1}, over its limit {vmax[j] / 1000:.1f} deg/s")
            if 0 < i < len(q) - 1:
                a = (q[i + 1][j] - 2 * row[j] + q[i - 1][j]) / dt ** 2
                peak_a[j] = max(peak_a[j], abs(a) / amax[j])
                if abs(a) > amax[j] + atol:
                    problems.append(f"{at(i)}: joint {j + 1} accelerates at {abs(a) / 1000:.0f} deg/s^2, over "
                                    f"its limit {amax[j] / 1000:.0f} deg/s^2")

    m = doc["mount"]
    mount = _rpy_matrix(m["roll_deg"], m["pitch_deg"], m["yaw_deg"], (m["x_mm"], m["y_mm"], m["z_mm"]))
    worst_mm, worst_deg, rows = (0.0, None), (0.0, None), []
    for c in doc["captures"]:
        s, name = c["sample"], c["name"]
        where = f"capture {name} (sample {s}, t = {c['time']:.3f} s)"
        if not 0 <= s < len(q) or abs(c["time"] - s * dt) > 0.5 * dt:
            problems.append(f"{where}: its sample is not the one at its time (or off the trajectory)")
            continue
        if c["joints"] != q[s]:
            problems.append(f"{where}: its joints are not sample {s}'s")
        cam = _matmul(flange_mm(fk, [v * math.pi / 180000.0 for v in q[s]]), mount)
        pose = c["camera_base_mm"]
        plan = pose["matrix"]
        own = _rpy_matrix(*pose["rpy_deg"], pose["position"])
        if max(abs(own[i][3] - plan[i][3]) for i in range(3)) > 1e-3 or _rotation_error_deg(own, plan) > 1e-3:
            problems.append(f"{where}: its camera_base_mm position/rpy_deg and matrix disagree")
        e_mm = math.sqrt(sum((cam[i][3] - plan[i][3]) ** 2 for i in range(3)))
        e_deg = _rotation_error_deg(cam, plan)
        rows.append((name, c["time"], e_mm, e_deg))
        worst_mm = max(worst_mm, (e_mm, name), key=lambda w: w[0])
        worst_deg = max(worst_deg, (e_deg, name), key=lambda w: w[0])
        if e_mm > tol_mm:
            problems.append(f"{where}: the camera is {e_mm:.3f} mm from its planned position "
                            f"(tolerance {tol_mm:g} mm)")
        if e_deg > tol_deg:
            problems.append(f"{where}: the camera is turned {e_deg:.3f} deg from its planned orientation "
                            f"(tolerance {tol_deg:g} deg)")
    return problems, {"peak_v": peak_v, "peak_a": peak_a, "used": used, "rows": rows,
                      "worst_mm": worst_mm, "worst_deg": worst_deg}


def summary(path, doc, rep, tol_mm, tol_deg):
    q, dt = doc["samples"]["joints"], float(doc["dt"])
    lim = doc["limits"]
    out = [f"{path}: {len(q)} samples at {1 / dt:g} Hz, {(len(q) - 1) * dt:.2f} s of robot motion, "
           f"{len(doc['captures'])} captures, camera mount {doc['mount'].get('text', '?')}",
           "joint  used (deg)             range (deg)          peak vel  peak acc"]
    for j in range(6):
        u = rep["used"][j]
        out.append(f"j{j + 1}     {u[0] / 1000:8.2f} .. {u[1] / 1000:7.2f}   {lim['joint_min'][j] / 1000:8.2f} .. "
                   f"{lim['joint_max'][j] / 1000:7.2f}   {100 * rep['peak_v'][j]:6.1f}%   {100 * rep['peak_a'][j]:6.1f}%")
    if rep["rows"]:
        (emm, nmm), (edeg, ndeg) = rep["worst_mm"], rep["worst_deg"]
        out.append(f"camera at the captures (piper_sdk FK + mount vs plan): worst {emm:.4f} mm ({nmm}), "
                   f"{edeg:.4f} deg ({ndeg}); tolerance {tol_mm:g} mm, {tol_deg:g} deg")
    return "\n".join(out)


# ---------------------------------------------------------------- the arm

def _feedback(piper):
    js = piper.GetArmJointMsgs()
    s = js.joint_state
    return js.time_stamp, [s.joint_1, s.joint_2, s.joint_3, s.joint_4, s.joint_5, s.joint_6]


def _fault(piper):
    code = int(piper.GetArmStatus().arm_status.arm_status)
    return FAULTS.get(code) and f"the arm reports {FAULTS[code]} (status 0x{code:02X})"


class Streamer:
    def __init__(self, piper, speed, rate):
        self.piper, self.speed, self.period, self.ticks = piper, speed, 1.0 / rate, 0

    def send(self, row):
        self.piper.MotionCtrl_2(0x01, 0x01, self.speed, 0x00)
        self.piper.JointCtrl(*row)
        self.ticks += 1
        if self.ticks % 20 == 0:
            f = _fault(self.piper)
            if f:
                raise ArmError(f"{f}: stopped the stream")

    def hold_until_near(self, row, tol_deg, timeout):
        """Send ``row`` until the feedback is within tol_deg on every joint; the worst error (deg)
        and whether it got there."""
        end = time.monotonic() + timeout
        while True:
            err = max(abs(a - b) for a, b in zip(_feedback(self.piper)[1], row)) / 1000.0
            if err <= tol_deg or time.monotonic() > end:
                return err, err <= tol_deg
            self.send(row)
            time.sleep(self.period)


def connect(can, make_arm=None):
    if make_arm is None:
        try:
            from piper_sdk import C_PiperInterface_V2 as make_arm
        except ImportError as e:
            raise ArmError(f"piper_sdk is not installed ({e}): pip install piper_sdk python-can") from None
    try:
        piper = make_arm(can)
        piper.ConnectPort()
    except Exception as e:
        raise ArmError(f"cannot open CAN port {can!r} ({e}); bring it up first (piper_sdk's "
                       f"can_activate.sh {can} 1000000)") from None
    end = time.monotonic() + 2.0
    while _feedback(piper)[0] == 0:
        if time.monotonic() > end:
            raise ArmError(f"no joint feedback from the arm on {can!r} within 2 s: is it powered and on this port?")
        time.sleep(0.02)
    return piper


def enable(piper, timeout):
    end = time.monotonic() + timeout
    while not piper.EnablePiper():
        if time.monotonic() > end:
            raise ArmError(f"the arm did not enable within {timeout:g} s: check its power and emergency stop, "
                           f"and that nothing else drives it (teach mode, another program)")
        time.sleep(0.01)


def blend(a, b, vmax_deg, amax_deg):
    """Rows from a to b (0.001 deg) on a cosine blend at 50 Hz, peaking under vmax/amax (deg/s, deg/s^2)."""
    d = max(abs(y - x) for x, y in zip(a, b)) / 1000.0
    T = max(0.5, math.pi / 2 * d / vmax_deg, math.pi * math.sqrt(d / (2 * amax_deg)))
    n = max(1, int(math.ceil(T * 50)))
    return [[round(x + (y - x) * (1 - math.cos(math.pi * k / n)) / 2) for x, y in zip(a, b)] for k in range(1, n + 1)], T


def replay(doc, args, make_arm=None, clock=time.monotonic):
    q, dt = doc["samples"]["joints"], float(doc["dt"])
    caps = sorted(doc["captures"], key=lambda c: c["sample"])
    piper = connect(args.can, make_arm)
    lo, hi = doc["limits"]["joint_min"], doc["limits"]["joint_max"]
    vcap = min(doc["limits"]["velocity"]) / 1000.0

    def first_move():   # from the arm's feedback, clamped: never send past a limit
        start = [min(max(v, a), b) for v, a, b in zip(_feedback(piper)[1], lo, hi)]
        return (start,) + blend(start, q[0], min(args.first_speed, vcap), 30.0)
    start, path, T = first_move()
    print(f"the arm is on {args.can}; the first move goes up to "
          f"{max(abs(a - b) for a, b in zip(start, q[0])) / 1000:.1f} deg (a joint) in {T:.1f} s, then the "
          f"scan streams {(len(q) - 1) * dt:.1f} s at speed {args.speed}%", flush=True)
    if not args.yes:
        input("keep the emergency stop at hand; press Enter to enable the arm and start (Ctrl-C cancels) ")
    enable(piper, args.enable_timeout)
    f = _fault(piper)
    if f:
        raise ArmError(f"{f}: clear it (teach pendant or piper_sdk's reset) before replaying")
    start, path, T = first_move()       # again: the arm may have moved while disabled
    st = Streamer(piper, args.speed, args.rate)
    where = "during the first move"
    try:
        for row in path:
            st.send(row)
            time.sleep(0.02)
        err, ok = st.hold_until_near(q[0], args.settle_deg, args.settle_timeout)
        if not ok:
            raise ArmError(f"the arm did not reach the first sample within {args.settle_timeout:g} s "
                           f"({err:.2f} deg off, tolerance {args.settle_deg:g} deg)")
        print(f"at the first sample ({err:.3f} deg); streaming {(len(q) - 1) * dt:.1f} s at {args.rate:g} Hz, "
              f"speed {args.speed}%", flush=True)
        # stream time advances by at most two periods a tick: a stalled loop slows the replay
        # down instead of sending the arm a jump
        n, ci, t, last = len(q), 0, 0.0, clock()
        while True:
            now = clock()
            t, last = t + min(now - last, 2 * st.period), now
            if ci < len(caps) and t >= caps[ci]["sample"] * dt:
                c, s = caps[ci], caps[ci]["sample"]
                ci += 1
                st.send(q[s])
                where = f"at capture {c['name']}"
                at_rest = (s > 0 and q[s - 1] == q[s]) or (s + 1 < n and q[s + 1] == q[s])
                if at_rest:
                    err, ok = st.hold_until_near(q[s], args.settle_deg, args.capture_settle)
                    note = f"arm within {err:.3f} deg" if ok else f"NOT settled: {err:.2f} deg off"
                else:
                    note = "moving: not held"
                print(f"capture {c['name']:<16} t = {s * dt:7.2f} s  ({note})", flush=True)
                if args.pause_at_captures and at_rest:
                    input("  take the picture, then press Enter to go on (Ctrl-C stops) ")
                t, last = s * dt, clock()      # go on from the capture's sample
                continue
            if t >= (n - 1) * dt:
                st.send(q[-1])
                break
            i = min(int(t / dt), n - 2)
            f = t / dt - i
            where = f"near sample {i} (t = {t:.2f} s)"
            st.send([round(a + (b - a) * f) for a, b in zip(q[i], q[i + 1])])
            time.sleep(max(0.0, st.period - (clock() - now)))
        err, _ = st.hold_until_near(q[-1], args.settle_deg, args.settle_timeout)
        print(f"done: the arm holds the last sample ({err:.3f} deg off); it stays enabled", flush=True)
    except (KeyboardInterrupt, EOFError):
        print(f"\nstopped with Ctrl-C {where}: nothing more is sent, the arm holds its last target and "
              f"stays enabled", flush=True)
        return 130
    return 0


# ---------------------------------------------------------------- the command

def main(argv=None, make_arm=None):
    ap = argparse.ArgumentParser(description="Replay an Auto3R scan trajectory on an AgileX Piper arm.")
    ap.add_argument("trajectory", help="trajectory.json written by Auto3R")
    ap.add_argument("--can", default="can0", help="CAN port (default can0)")
    ap.add_argument("--speed", type=int, default=30, help="the arm's speed percentage, 1-100 (default 30)")
    ap.add_argument("--rate", type=float, default=200.0, help="streaming rate, Hz (default 200)")
    ap.add_argument("--dry-run", action="store_true", help="check the file and print a summary; send nothing")
    ap.add_argument("--tolerance-mm", type=float, default=0.1, help="capture position tolerance (default 0.1 mm)")
    ap.add_argument("--tolerance-deg", type=float, default=0.05, help="capture rotation tolerance (default 0.05 deg)")
    ap.add_argument("--pause-at-captures", action="store_true", help="wait for Enter at every capture")
    ap.add_argument("--yes", action="store_true", help="start without asking")
    ap.add_argument("--first-speed", type=float, default=10.0, help="joint speed of the first move, deg/s (default 10)")
    ap.add_argument("--settle-deg", type=float, default=0.5, help="joint feedback tolerance, deg (default 0.5)")
    ap.add_argument("--settle-timeout", type=float, default=10.0, help="wait at the first/last sample, s (default 10)")
    ap.add_argument("--capture-settle", type=float, default=2.0, help="wait at each capture, s (default 2)")
    ap.add_argument("--enable-timeout", type=float, default=5.0, help="wait for the arm to enable, s (default 5)")
    args = ap.parse_args(argv)
    if not 1 <= args.speed <= 100 or not 10 <= args.rate <= 1000 or min(args.tolerance_mm, args.tolerance_deg,
                                                                         args.first_speed, args.settle_deg) <= 0:
        ap.error("--speed is 1-100, --rate 10-1000 Hz, tolerances and --first-speed positive")
    try:
        doc = load(args.trajectory)
    except BadFile as e:
        print(f"replay_piper: {args.trajectory} is not an Auto3R Piper trajectory: {e}", file=sys.stderr)
        return 2
    try:
        try:
            from piper_sdk import C_PiperForwardKinematics
        except ImportError as e:
            raise ArmError(f"piper_sdk is not installed ({e}): pip install piper_sdk python-can") from None
        fk = C_PiperForwardKinematics(doc.get("kinematics", {}).get("dh_is_offset", 1))
        problems, rep = check(doc, args.tolerance_mm, args.tolerance_deg, fk)
        print(summary(args.trajectory, doc, rep, args.tolerance_mm, args.tolerance_deg), flush=True)
        if problems:
            for p in problems[:MAX_PROBLEMS]:
                print(f"problem: {p}", file=sys.stderr)
            more = len(problems) - MAX_PROBLEMS
            print(f"{len(problems)} problem(s){f' ({more} more not shown)' if more > 0 else ''}: nothing sent",
                  file=sys.stderr)
            return 1
        if args.dry_run:
            print("dry run OK: every sample is within the limits and every capture matches; nothing sent")
            return 0
        if max(rep["peak_v"]) * 100 > args.speed:
            print(f"note: the plan reaches {100 * max(rep['peak_v']):.0f}% of a joint's speed limit, above "
                  f"--speed {args.speed}: the arm may lag the stream (it settles at each capture)")
        return replay(doc, args, make_arm)
    except ArmError as e:
        print(f"replay_piper: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("\ncancelled before any motion", file=sys.stderr)
        return 130
    except EOFError:
        print("replay_piper: no terminal to confirm the start on: pass --yes", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
