"""Export a house (:class:`SceneArrays`) as MJCF geoms: for C MuJoCo, MJX and ray-caster parity.

Numbers are written with ``repr(float(x))`` of the float32 values, so MuJoCo (doubles) reads the
exact same geometry the JAX renderer uses. Thin floor / ceiling slabs use a power-of-two half
thickness (``SLAB_HALF``) so that ``pos -/+ size`` is exact: a floor slab's top is exactly z = 0
and the ceiling slab's bottom exactly z = ceiling_height.

Geom names (unique, parseable): ``box{i}_obj{obj}_cat{cat}_{category}``,
``cyl{i}_obj{obj}_cat{cat}_{category}``, ``floor_room{r}``, ``ceiling``, ``floor_plane``.
:func:`geom_category` maps a name back to its category id.
"""

from __future__ import annotations

import re

import numpy as np

from vln_jax.world import scene_arrays as sa
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CATEGORY_NAMES, CEILING_RGB

SLAB_HALF = 2.0**-6  # metres (0.015625): half thickness of the floor and ceiling slabs
CEILING_MARGIN = 1.0  # metres the ceiling slab extends beyond the bounds (covers outer walls)


def _f(x) -> str:
    return repr(float(x))


def _v(xs) -> str:
    return " ".join(_f(x) for x in np.asarray(xs).ravel())


def _cat_name(cat: int) -> str:
    return CATEGORY_NAMES[cat] if 0 <= cat < len(CATEGORY_NAMES) else f"cat{cat}"


def _rgba(rgb) -> str:
    return _v(list(np.asarray(rgb, np.float64)) + [1.0])


def house_geoms_xml(scene: sa.SceneArrays, *, collide: bool = False) -> list[str]:
    """One ``<geom .../>`` string per house primitive (masked ones only), world frame, group 0.

    collide=False: every geom is visual (contype="0" conaffinity="0").
    collide=True: furniture and wall boxes/cylinders get contype="0" conaffinity="2" (so bodies
    with contype bit 2 collide with them); floor and ceiling slabs stay visual.
    """
    s = {k: np.asarray(v) for k, v in scene._asdict().items()}
    if s["box_center"].ndim != 2:
        raise ValueError(
            f"house_geoms_xml: expected one house (box_center [NB, 3]); got {s['box_center'].shape}"
        )
    solid = 'contype="0" conaffinity="2"' if collide else 'contype="0" conaffinity="0"'
    visual = 'contype="0" conaffinity="0"'
    out: list[str] = []
    for i in np.flatnonzero(s["box_mask"]):
        obj, cat = int(s["box_obj"][i]), int(s["box_cat"][i])
        out.append(
            f'<geom name="box{i}_obj{obj}_cat{cat}_{_cat_name(cat)}" type="box" pos="{_v(s["box_center"][i])}" '
            f'size="{_v(s["box_half"][i])}" rgba="{_rgba(s["box_rgb"][i])}" group="0" {solid}/>'
        )
    for i in np.flatnonzero(s["cyl_mask"]):
        obj, cat = int(s["cyl_obj"][i]), int(s["cyl_cat"][i])
        out.append(
            f'<geom name="cyl{i}_obj{obj}_cat{cat}_{_cat_name(cat)}" type="cylinder" pos="{_v(s["cyl_center"][i])}" '
            f'size="{_f(s["cyl_radius"][i])} {_f(s["cyl_half_height"][i])}" rgba="{_rgba(s["cyl_rgb"][i])}" '
            f'group="0" {solid}/>'
        )
    for r in np.flatnonzero(s["room_mask"]):
        x0, y0, x1, y1 = (float(v) for v in s["room_rect"][r])
        out.append(
            f'<geom name="floor_room{r}" type="box" pos="{_v([(x0 + x1) / 2, (y0 + y1) / 2, -SLAB_HALF])}" '
            f'size="{_v([(x1 - x0) / 2, (y1 - y0) / 2, SLAB_HALF])}" rgba="{_rgba(s["room_floor_rgb"][r])}" '
            f'group="0" {visual}/>'
        )
    bx0, by0, bx1, by1 = (float(v) for v in s["bounds"])
    m = CEILING_MARGIN
    h = float(s["ceiling_height"])
    out.append(
        f'<geom name="ceiling" type="box" pos="{_v([(bx0 + bx1) / 2, (by0 + by1) / 2, h + SLAB_HALF])}" '
        f'size="{_v([(bx1 - bx0) / 2 + m, (by1 - by0) / 2 + m, SLAB_HALF])}" rgba="{_rgba(CEILING_RGB)}" '
        f'group="0" {visual}/>'
    )
    return out


def house_only_mjcf(scene: sa.SceneArrays, *, collide: bool = False) -> str:
    """A complete, loadable ``<mujoco>`` model: the house geoms plus an infinite floor plane."""
    geoms = "\n    ".join(house_geoms_xml(scene, collide=collide))
    return f"""<mujoco model="house">
  <compiler angle="radian"/>
  <worldbody>
    <geom name="floor_plane" type="plane" pos="0 0 0" size="0 0 0.05" rgba="0.5 0.5 0.5 1" group="0"/>
    {geoms}
  </worldbody>
</mujoco>
"""


_CAT_RE = re.compile(r"_cat(-?\d+)_")


def geom_category(name: str) -> int:
    """Category id of a geom named by :func:`house_geoms_xml` / :func:`house_only_mjcf`."""
    if name == "ceiling":
        return CAT_CEILING
    if name == "floor_plane" or name.startswith("floor_room"):
        return CAT_FLOOR
    m = _CAT_RE.search(name)
    if not m:
        raise ValueError(f"geom name {name!r} was not written by vln_jax.world.mjcf")
    return int(m.group(1))
