"""Pinhole camera: mounts on the Go2 trunk, intrinsics, per-pixel ray directions, pose checks.

Camera frame convention (body-like, the same as the trunk frame):
    x forward (the optical axis), y left, z up.
Image convention: pixel (row i, column j) has its centre at (u, v) = (j + 0.5, i + 0.5);
u grows to the right (= camera -y), v grows downwards (= camera -z). The principal point is
the image centre (cx, cy) = (W / 2, H / 2); pixels are square (fx = fy), so ``fov_deg`` is the
horizontal field of view and the vertical one follows from the aspect ratio.

Depth convention: depth is the distance from the camera centre to the plane through the hit
point perpendicular to the optical axis (z-buffer depth, *not* the distance along the ray):
``depth = t * cos(angle between ray and optical axis) = t * dir_cam[0]``; clipped to
``max_depth``; rays that hit nothing read ``max_depth``.

Quaternions are (w, x, y, z), rotating vectors from the camera/trunk frame to the world frame.
A camera looks along its trunk's +x (no extra pitch), so ``camera quat == trunk quat``.

Non-finite poses: a camera pose with a NaN/inf entry (or a zero quaternion) is an *error*, never a
black image. Host code calls :func:`check_pose` (raises ``ValueError``); jitted code cannot raise,
so :func:`pose_valid` returns a traced ``bool`` that the renderer stores in ``Frame.valid`` and
uses to poison the depth image with NaN; ``render.render_checked`` raises on the host when any
``valid`` is False.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import CameraConfig

# Offsets of the camera centre in the trunk frame, metres. Both look along the trunk's +x.
MOUNTS: dict[str, tuple[float, float, float]] = {
    "head": (0.33, 0.0, 0.04),  # Go2 front camera on the head (site head_camera in go2.xml)
    "mast": (0.0, 0.0, 0.5),  # VLN-CE-Isaac style: 0.5 m above the base (site mast_camera)
}

DEPTH_CONVENTION = (
    "z-buffer depth in metres: distance from the camera centre to the hit point projected on the "
    "optical axis (t * cos angle), clipped to max_depth; no hit -> max_depth; float32"
)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised here).

    q: [4] -> [3, 3], columns are the rotated frame's axes in world coordinates.
    """
    q = q / jnp.linalg.norm(q)  # [4]
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )  # [3, 3]


def rotate(mat: jax.Array, v: jax.Array) -> jax.Array:
    """mat [3, 3] @ v [..., 3] written elementwise (no matmul, so no TF32/bf16 precision loss)."""
    return v[..., 0:1] * mat[:, 0] + v[..., 1:2] * mat[:, 1] + v[..., 2:3] * mat[:, 2]  # [..., 3]


def mount_offset(mount: str) -> jax.Array:
    """[3] float32: the camera position of ``mount`` (a MOUNTS key) in the trunk frame, metres."""
    if mount not in MOUNTS:
        raise ValueError(f"camera.mount={mount!r}: must be one of {sorted(MOUNTS)}")
    return jnp.asarray(MOUNTS[mount], jnp.float32)


def camera_pose(
    trunk_pos: jax.Array, trunk_quat_wxyz: jax.Array, mount: str | jax.Array
) -> tuple[jax.Array, jax.Array]:
    """World pose of the camera on the trunk.

    trunk_pos: [3] metres, world frame; trunk_quat_wxyz: [4] trunk -> world; mount: a MOUNTS key,
    or its trunk-frame offset [3] (:func:`mount_offset`; an array may be traced, so one compiled
    program serves every mount).
    Returns (pos [3] metres world frame, quat_wxyz [4] camera -> world, normalised).
    """
    offset = mount_offset(mount) if isinstance(mount, str) else jnp.asarray(mount, jnp.float32)  # [3] trunk frame
    trunk_pos = jnp.asarray(trunk_pos, jnp.float32)  # [3]
    trunk_quat = jnp.asarray(trunk_quat_wxyz, jnp.float32)  # [4]
    pos = trunk_pos + rotate(quat_to_mat(trunk_quat), offset)  # [3]
    quat = trunk_quat / jnp.linalg.norm(trunk_quat)  # [4]
    return pos, quat


def intrinsics(cfg: CameraConfig) -> dict:
    """Pinhole intrinsics of ``cfg`` (pixel units; principal point at the image centre)."""
    fx = (cfg.width / 2.0) / math.tan(math.radians(cfg.fov_deg) / 2.0)
    fy = fx  # square pixels
    fov_y = math.degrees(2.0 * math.atan((cfg.height / 2.0) / fy))
    return {
        "width": cfg.width,
        "height": cfg.height,
        "fov_deg": cfg.fov_deg,  # horizontal
        "fov_y_deg": fov_y,  # vertical, from the aspect ratio
        "fx": fx,
        "fy": fy,
        "cx": cfg.width / 2.0,
        "cy": cfg.height / 2.0,
        "max_depth": cfg.max_depth,
        "depth": DEPTH_CONVENTION,
        "frame": "camera x forward (optical axis), y left, z up; image u right (-y), v down (-z)",
    }


def ray_directions(cfg: CameraConfig) -> np.ndarray:
    """Unit ray directions through the pixel centres, camera frame.

    Returns [H, W, 3] float32 (a numpy constant: it depends only on the static config).
    ``dirs[..., 0]`` is the cosine of the angle to the optical axis (depth = t * dirs[..., 0]).
    """
    k = intrinsics(cfg)
    u = np.arange(cfg.width, dtype=np.float64) + 0.5  # [W]
    v = np.arange(cfg.height, dtype=np.float64) + 0.5  # [H]
    uu, vv = np.meshgrid(u, v)  # [H, W] each
    d = np.stack(
        [np.ones_like(uu), -(uu - k["cx"]) / k["fx"], -(vv - k["cy"]) / k["fy"]], axis=-1
    )  # [H, W, 3]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d.astype(np.float32)


def project(cfg: CameraConfig, p_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (u, v) of camera-frame points p_cam [..., 3] (x > 0); [..., 2]."""
    k = intrinsics(cfg)
    p = np.asarray(p_cam, np.float64)
    return np.stack(
        [k["cx"] - k["fx"] * p[..., 1] / p[..., 0], k["cy"] - k["fy"] * p[..., 2] / p[..., 0]], -1
    )


def pose_valid(pos: jax.Array, quat: jax.Array) -> jax.Array:
    """Traceable validity of a camera pose: all finite and a non-zero quaternion.

    pos: [..., 3], quat: [..., 4] -> [...] bool. Use inside jit (no host callback).
    """
    finite = jnp.all(jnp.isfinite(pos), axis=-1) & jnp.all(jnp.isfinite(quat), axis=-1)
    return finite & (jnp.sum(quat * quat, axis=-1) > 1e-12)


def check_pose(pos, quat) -> None:
    """Host-side check of concrete poses ([..., 3] and [..., 4]); raises ValueError when bad.

    Traced inputs (inside jit) cannot be checked here: they pass through, and the renderer's
    ``Frame.valid`` flag carries the check out of the jitted function instead.
    """
    try:
        p = np.asarray(pos, np.float64)
        q = np.asarray(quat, np.float64)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return  # traced: checked through Frame.valid instead
    if p.shape[-1:] != (3,) or q.shape[-1:] != (4,) or p.shape[:-1] != q.shape[:-1]:
        raise ValueError(
            f"camera pose: pos must be [..., 3] and quat [..., 4] with one batch shape; got {p.shape}, {q.shape}"
        )
    bad_p = ~np.all(np.isfinite(p), axis=-1)
    bad_q = ~np.all(np.isfinite(q), axis=-1)
    if np.any(bad_p) or np.any(bad_q):
        idx = np.argwhere(np.atleast_1d(bad_p | bad_q)).ravel().tolist()
        raise ValueError(
            f"camera pose is non-finite (pos or quat has NaN/inf) at batch index {idx}: "
            f"pos={p.tolist() if p.ndim == 1 else '...'} quat={q.tolist() if q.ndim == 1 else '...'}"
        )
    zero = np.sum(q * q, axis=-1) <= 1e-12
    if np.any(zero):
        idx = np.argwhere(np.atleast_1d(zero)).ravel().tolist()
        raise ValueError(f"camera pose quat has zero norm (not a rotation) at batch index {idx}")
