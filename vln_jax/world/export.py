"""Write a house to disk: MJCF with the Go2, top-down map, JSON spec and rendered frames."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET

import cv2
import numpy as np

from vln_jax.config import WorldConfig, to_dict
from vln_jax.world import catalog, robot
from vln_jax.world.scene import House, generate_house


def free_poses(
    house: House, cfg: WorldConfig, n: int, rng: np.random.Generator, open_cells: int = 0
) -> np.ndarray:
    """[n, 3] (x, y, yaw) on reachable free floor (occupancy grid of the geodesics).

    ``open_cells`` > 0 keeps only cells whose (2 open_cells + 1)^2 neighbourhood is reachable
    too (``geodesic.open_floor``): about ``clearance + open_cells * cell_size`` metres from every
    obstacle instead of ``clearance``. A free cell is only 0.3 m from obstacles while the Go2's
    rear knees reach 0.41 m from its trunk centre, so a robot placed at a random yaw on any free
    cell can start inside a wall or a bed. Raises ValueError if no cell is left.
    """
    from vln_jax.world.scene import reachability_report

    reach, _, _ = reachability_report(house, cfg.geodesic)
    from vln_jax.world.geodesic import grid_origin, open_floor

    origin = np.asarray(grid_origin(house.to_arrays(), cfg.geodesic))
    if open_cells > 0:
        reach = open_floor(reach, open_cells)
    cells = np.argwhere(reach)
    if len(cells) == 0:
        raise ValueError(
            f"house {house.seed}: no reachable cell with {open_cells} free cells all around"
        )
    pick = cells[rng.integers(len(cells), size=n)]
    xy = origin + (pick + 0.5) * cfg.geodesic.cell_size
    yaw = rng.uniform(-np.pi, np.pi, size=n)
    return np.concatenate([xy, yaw[:, None]], axis=1).astype(np.float64)


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def house_mjcf(house: House, start: tuple[float, float, float] | None = None) -> str:
    """Full MJCF: the Go2 (home pose at ``start`` = (x, y, yaw)) and every house geom colliding."""
    from vln_jax.world import mjcf

    geoms = mjcf.house_geoms_xml(house.to_arrays(), collide=True)
    xml = robot.go2_world_xml(extra_worldbody=geoms, floor=True)
    if start is None:
        return xml
    root = ET.fromstring(xml)
    qpos = robot.HOME_QPOS.copy()
    qpos[0:2] = start[0:2]
    qpos[3:7] = yaw_quat(start[2])
    for key in root.iter("key"):
        if key.get("name") == "home":
            key.set("qpos", " ".join(f"{v:.6g}" for v in qpos))
    for body in root.iter("body"):
        if body.get("name") == "trunk":
            body.set("pos", f"{start[0]:.4f} {start[1]:.4f} {qpos[2]:.4f}")
            body.set("quat", " ".join(f"{v:.6g}" for v in yaw_quat(start[2])))
    return ET.tostring(root, encoding="unicode")


def semantic_palette(ids: np.ndarray) -> np.ndarray:
    """[..., 3] uint8 colour for integer ids (stable hash colours, 0 -> black)."""
    ids = ids.astype(np.int64) + 1
    rgb = np.stack([(ids * 97) % 255, (ids * 57 + 80) % 255, (ids * 151 + 30) % 255], axis=-1)
    return np.where(ids[..., None] <= 1, 0, rgb).astype(np.uint8)


def write_scene(seed: int, cfg: WorldConfig, out: str, n_frames: int = 0) -> dict:
    from vln_jax.viz.topdown import save_map

    house = generate_house(seed, cfg.scene, cfg.geodesic)
    rng = np.random.default_rng([seed, 7])
    poses = free_poses(house, cfg, max(n_frames, 1), rng)
    mjcf_path = os.path.join(out, "house.xml")
    with open(mjcf_path, "w") as f:
        f.write(house_mjcf(house, tuple(poses[0])))
    map_path = os.path.join(out, "map.png")
    save_map(house, map_path, poses=poses[:n_frames] if n_frames else None)
    frames = render_frames(house, cfg, poses[:n_frames], out) if n_frames else []
    spec = {
        "seed": seed,
        "config": to_dict(cfg),
        "house": house.to_dict(),
        "category_names": list(catalog.CATEGORY_NAMES),
        "frames": frames,
    }
    spec_path = os.path.join(out, "house.json")
    tmp = spec_path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(spec, f, indent=1)
    os.replace(tmp, spec_path)
    return {
        "mjcf": mjcf_path,
        "map": map_path,
        "spec": spec_path,
        "frames": len(frames),
        "house": house,
    }


def render_frames(house: House, cfg: WorldConfig, poses: np.ndarray, out: str) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from vln_jax.world import camera, render

    fdir = os.path.join(out, "frames")
    os.makedirs(fdir, exist_ok=True)
    scene = house.to_arrays()
    trunk_pos = np.concatenate(
        [poses[:, :2], np.full((len(poses), 1), robot.STANDING_HEIGHT)], axis=1
    )
    trunk_quat = np.stack([yaw_quat(y) for y in poses[:, 2]])
    cam = jax.vmap(lambda p, q: camera.camera_pose(p, q, cfg.camera.mount))(
        jnp.asarray(trunk_pos), jnp.asarray(trunk_quat)
    )
    scenes = jax.tree.map(
        lambda x: np.broadcast_to(np.asarray(x), (len(poses), *np.shape(x))), scene
    )
    frames = render.render_checked(scenes, np.asarray(cam[0]), np.asarray(cam[1]), cfg.camera)
    intr = camera.intrinsics(cfg.camera)
    records = []
    for k in range(len(poses)):
        rgb = np.asarray(frames.rgb[k])
        depth = np.asarray(frames.depth[k], dtype=np.float32)
        sem = np.asarray(frames.semantic[k], dtype=np.int32)
        names = {
            "rgb": f"frames/rgb_{k}.png",
            "depth": f"frames/depth_{k}.npy",
            "semantic": f"frames/semantic_{k}.npy",
            "semantic_png": f"frames/semantic_{k}.png",
        }
        cv2.imwrite(os.path.join(out, names["rgb"]), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        np.save(os.path.join(out, names["depth"]), depth)
        np.save(os.path.join(out, names["semantic"]), sem)
        cv2.imwrite(
            os.path.join(out, names["semantic_png"]),
            cv2.cvtColor(semantic_palette(sem[..., 1]), cv2.COLOR_RGB2BGR),
        )
        records.append(
            {
                "index": k,
                "files": names,
                "trunk_pose": {
                    "position": trunk_pos[k].tolist(),
                    "quat_wxyz": trunk_quat[k].tolist(),
                },
                "camera_pose": {
                    "position": np.asarray(cam[0][k]).tolist(),
                    "quat_wxyz": np.asarray(cam[1][k]).tolist(),
                    "frame": "world; camera x forward (optical axis), y left, z up",
                },
                "intrinsics": intr,
                "depth_stats": {
                    "min": float(depth.min()),
                    "max": float(depth.max()),
                    "mean": float(depth.mean()),
                },
            }
        )
    return records
