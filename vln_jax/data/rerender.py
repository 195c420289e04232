"""Frames of stored episodes re-rendered from the scene seed and the stored camera poses.

A native shard stores, per observation, the exact float32 camera pose the generator rendered
from (``camera.camera_pose`` of the trunk, passed through an optimisation barrier so the renderer
saw exactly these numbers). The house is a pure function of its seed and the dataset's scene /
geodesic config, and the renderer a pure function of house and pose, so the frames come back
bit-identical to the ones seen at generation (tests/data/test_generate.py checks it), and a
dataset needs no images on disk.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import CameraConfig, GeodesicConfig, SceneConfig
from vln_jax.data.shards import Episode
from vln_jax.sim_jit import sim_jit
from vln_jax.world import render
from vln_jax.world.scene import generate_house
from vln_jax.world.scene_arrays import SceneArrays, stack


class HouseCache:
    """Houses by seed (generated once)."""

    def __init__(self, scene: SceneConfig, geo: GeodesicConfig):
        self.scene, self.geo = scene, geo
        self._houses: dict[int, object] = {}

    def house(self, seed: int):  # noqa: ANN201
        if seed not in self._houses:
            self._houses[seed] = generate_house(int(seed), self.scene, self.geo)
        return self._houses[seed]

    def arrays(self, seed: int) -> SceneArrays:
        return self.house(seed).to_arrays()


@functools.partial(sim_jit, static_argnames=("cam",))
def _render_rows(scenes: SceneArrays, idx: jax.Array, pos: jax.Array, quat: jax.Array, cam: CameraConfig):
    """Frames of cameras [N] (pos [N, 3], quat [N, 4]) in houses ``scenes[idx]``."""
    sc = jax.tree.map(lambda x: x[idx], scenes)
    return render.render_batch(sc, pos, quat, cam)


def render_poses(scenes: SceneArrays, idx: np.ndarray, pos: np.ndarray, quat: np.ndarray, cam: CameraConfig,
                 batch: int = 64) -> dict[str, np.ndarray]:
    """rgb [N, H, W, 3] uint8, depth [N, H, W] float32, semantic [N, H, W, 3] int32 of N cameras,
    rendered in batches of ``batch`` (the last one padded, so one compile serves all)."""
    n = len(idx)
    outs: dict[str, list[np.ndarray]] = {"rgb": [], "depth": [], "semantic": []}
    scenes_d = jax.tree.map(jnp.asarray, scenes)
    for a in range(0, n, batch):
        sl = np.arange(a, min(a + batch, n))
        pad = np.concatenate([sl, np.full(batch - len(sl), sl[-1])])
        fr = _render_rows(scenes_d, jnp.asarray(idx[pad], jnp.int32), jnp.asarray(pos[pad], jnp.float32),
                          jnp.asarray(quat[pad], jnp.float32), cam)
        fr = jax.device_get(fr)
        for k in outs:
            outs[k].append(np.asarray(getattr(fr, k))[: len(sl)])
    return {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in outs.items()}


def rerender(episodes: Sequence[Episode], scene: SceneConfig, geo: GeodesicConfig, cam: CameraConfig,
             batch: int = 64, houses: HouseCache | None = None) -> list[dict[str, np.ndarray]]:
    """Per episode its frames {rgb, depth, semantic} (leading axis T + 1, observation t after t
    actions), re-rendered from ``house_seed`` and the stored camera poses."""
    houses = houses or HouseCache(scene, geo)
    seeds = sorted({int(e.fields["house_seed"]) for e in episodes})
    if not seeds:
        return []
    where = {s: i for i, s in enumerate(seeds)}
    scenes = stack([houses.arrays(s) for s in seeds])
    idx = np.concatenate([np.full(len(e.steps["camera_pos"]), where[int(e.fields["house_seed"])]) for e in episodes])
    pos = np.concatenate([e.steps["camera_pos"] for e in episodes])
    quat = np.concatenate([e.steps["camera_quat"] for e in episodes])
    frames = render_poses(scenes, idx, pos, quat, cam, batch)
    out, a = [], 0
    for e in episodes:
        b = a + len(e.steps["camera_pos"])
        out.append({k: v[a:b] for k, v in frames.items()})
        a = b
    return out


def attach_images(episodes: Sequence[Episode], scene: SceneConfig, geo: GeodesicConfig, cam: CameraConfig,
                  batch: int = 64, houses: HouseCache | None = None) -> None:
    """Give every episode without stored images its re-rendered frames (in place)."""
    todo = [e for e in episodes if e.images is None]
    for e, fr in zip(todo, rerender(todo, scene, geo, cam, batch, houses)):
        e.images = fr
