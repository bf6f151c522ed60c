"""Camera conventions shared by the whole product (no bpy).

Conventions, used everywhere in core/:
- ``Camera.c2w`` is a 4x4 camera-to-world matrix in the **OpenCV** convention
  (x right, y down, z forward). Blender / OpenGL cameras look down -z with y up;
  convert with :func:`opencv_from_opengl` / :func:`opengl_from_opencv`.
- Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is (u + 0.5, v + 0.5). The principal
  point of an unshifted Blender camera is (W/2, H/2).
- Depth maps are **planar camera-space z** (distance along the optical axis), which is what
  Blender's Depth pass and the rasterizer's expected depth (paper eq. 2) both produce.
  :func:`ray_distance_from_z` converts when a ray distance is needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

# Flip y and z: OpenGL/Blender camera axes <-> OpenCV camera axes.
_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_from_opengl(c2w_gl: np.ndarray) -> np.ndarray:
    """Blender ``camera.matrix_world`` (OpenGL axes) -> OpenCV camera-to-world."""
    return np.asarray(c2w_gl, dtype=np.float64) @ _GL_CV


def opengl_from_opencv(c2w_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> Blender ``camera.matrix_world`` / nerfstudio transform_matrix."""
    return np.asarray(c2w_cv, dtype=np.float64) @ _GL_CV


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world for a camera at ``eye`` looking at ``target`` (world z is up)."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    forward = target - eye
    n = np.linalg.norm(forward)
    if n < 1e-12:
        raise ValueError("look_at: camera position equals the target")
    forward /= n
    up = np.asarray(up, dtype=np.float64)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up/down: pick another up vector
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def focal_from_lens(lens_mm: float, sensor_width_mm: float, sensor_height_mm: float,
                    sensor_fit: str, width: int, height: int) -> tuple[float, float]:
    """Blender lens/sensor -> focal length in pixels (square pixels), following Blender's
    sensor-fit rules: AUTO fits the sensor width to the larger image side."""
    fit = sensor_fit.upper()
    if fit == "AUTO":
        f = lens_mm / sensor_width_mm * max(width, height)
    elif fit == "HORIZONTAL":
        f = lens_mm / sensor_width_mm * width
    elif fit == "VERTICAL":
        f = lens_mm / sensor_height_mm * height
    else:
        raise ValueError(f"unknown sensor_fit {sensor_fit!r}")
    return f, f


@dataclass
class Camera:
    """A pinhole camera: intrinsics in pixels and an OpenCV camera-to-world pose."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: np.ndarray = field(default_factory=lambda: np.eye(4))
    near: float = 0.01
    far: float = 1000.0

    def __post_init__(self):
        self.c2w = np.asarray(self.c2w, dtype=np.float64).reshape(4, 4)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(self.c2w)):
            raise ValueError("camera pose contains NaN/inf")

    # --- constructors -------------------------------------------------------------------
    @classmethod
    def from_fov(cls, c2w, width: int, height: int, fov_x_deg: float, **kw) -> "Camera":
        fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
        return cls(width, height, fx, fx, width / 2, height / 2, c2w, **kw)

    @classmethod
    def from_blender(cls, matrix_world, lens_mm: float, sensor_width_mm: float, width: int,
                     height: int, sensor_height_mm: float = 24.0, sensor_fit: str = "AUTO",
                     shift_x: float = 0.0, shift_y: float = 0.0, **kw) -> "Camera":
        """From Blender camera data (``obj.matrix_world``, ``cam.lens``, ``cam.sensor_width`` ...)."""
        fx, fy = focal_from_lens(lens_mm, sensor_width_mm, sensor_height_mm, sensor_fit, width, height)
        s = max(width, height)
        return cls(width, height, fx, fy, width / 2 - shift_x * s, height / 2 + shift_y * s,
                   opencv_from_opengl(np.asarray(matrix_world, dtype=np.float64)), **kw)

    # --- derived ------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def w2c(self) -> np.ndarray:
        """World-to-camera (rigid inverse of c2w: R^T, -R^T t)."""
        R, t = self.c2w[:3, :3], self.c2w[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        return self.c2w[:3, 2].copy()

    @property
    def fov_x(self) -> float:
        """Horizontal field of view in radians."""
        return 2 * math.atan(self.width / (2 * self.fx))

    @property
    def fov_y(self) -> float:
        return 2 * math.atan(self.height / (2 * self.fy))

    def blender_matrix_world(self) -> np.ndarray:
        return opengl_from_opencv(self.c2w)

    def scaled(self, width: int, height: int) -> "Camera":
        """Same pose and field of view at another resolution."""
        sx, sy = width / self.width, height / self.height
        return Camera(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy,
                      self.c2w.copy(), self.near, self.far)

    def scaled_long_side(self, n: int) -> "Camera":
        """Same pose and field of view, the longer image side ``n`` px (the aspect kept)."""
        s = n / max(self.width, self.height)
        return self.scaled(max(1, int(round(self.width * s))), max(1, int(round(self.height * s))))

    # --- geometry -----------------------------------------------------------------------
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N,3) -> pixel coordinates (N,2) and camera z (N,)."""
        p = np.asarray(points, dtype=np.float64)
        w2c = self.w2c
        pc = p @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], 1)
        return uv, z

    def pixel_rays(self) -> np.ndarray:
        """Camera-space ray directions with z = 1 for every pixel centre, shape (H, W, 3)."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], -1)

    def backproject(self, depth_z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Planar-z depth map (H,W) -> world points (M,3) for pixels in ``mask`` (default: finite)."""
        depth_z = np.asarray(depth_z, dtype=np.float64)
        if depth_z.shape != (self.height, self.width):
            raise ValueError(f"depth map shape {depth_z.shape} != camera ({self.height}, {self.width})")
        if mask is None:
            mask = np.isfinite(depth_z) & (depth_z > 0) & (depth_z < 1e9)
        pc = self.pixel_rays()[mask] * depth_z[mask][:, None]
        return pc @ self.c2w[:3, :3].T + self.c2w[:3, 3]

    # --- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "c2w": self.c2w.tolist(), "near": self.near,
                "far": self.far}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]), np.array(d["c2w"]), float(d.get("near", 0.01)),
                   float(d.get("far", 1000.0)))


def distance_to_fit(radius: float, fov_rad: float, margin: float = 1.1) -> float:
    """Camera distance at which a sphere of ``radius`` fits inside a field of view ``fov_rad``."""
    if radius <= 0:
        raise ValueError("object radius must be positive")
    return margin * radius / math.sin(fov_rad / 2)
