"""The navigation env's mechanics with a standing policy (all-zero weights: joint targets = home).

The walking behaviour needs the trained locomotion policy (the Locomotion issue); here: arrival,
stop / subtasks, the step budget, bookkeeping, rendering, and batching.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import helpers
from tests.helpers import standing_policy
from vln_jax.config import CameraConfig, PhysicsConfig
from vln_jax.nav import env as nav
from vln_jax.nav.expert import FORWARD, STOP
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, physics, render

CAM = CameraConfig(width=16, height=16)


@pytest.fixture(scope="module")
def setup():
    g = helpers.goal_house(2)
    scene, f, centers, clear = g.scene, g.f, g.centers, g.clear  # clear: open floor (tests/helpers.py)
    near = centers[tuple(np.argwhere(clear & (f > 0.3) & (f < 0.8))[0])]  # within D_s of the goal set
    far = centers[tuple(helpers.far_cells(g)[0])]
    field = g.field
    fields = jnp.stack([field] * nav.MAX_SUBTASKS)
    world = physics.make_world(PhysicsConfig())
    envs = {lh: nav.NavEnv(world, standing_policy(), nav.NavConfig(long_horizon=lh, camera=CAM, max_control_steps=60))
            for lh in (False, True)}
    fns = {lh: (_with_mount(sim_jit(lambda sc, fi, n, st, cam, e=e: nav.reset(e, sc, fi, n, st, cam))),
                sim_jit(lambda s, a, e=e: nav.step(e, s, a))) for lh, e in envs.items()}
    return scene, fields, near, far, fns


def _with_mount(reset_jit):  # noqa: ANN001, ANN202
    """The jitted reset with the camera offset an argument (default: the config's head mount)."""
    head = camera.mount_offset(CAM.mount)
    return lambda sc, fi, n, st, cam=head: reset_jit(sc, fi, n, st, cam)


def start(xy):
    return jnp.array([xy[0], xy[1], 0.0], jnp.float32)


def test_arrival_ends_a_3_action_episode(setup):
    scene, fields, near, far, fns = setup
    reset, step = fns[False]
    s = reset(scene, fields, 1, start(near))
    assert float(s.distance) < 1.0 and not bool(s.done)
    s = step(s, jnp.int32(FORWARD))
    assert bool(s.done) and bool(s.success) and int(s.control_steps) == 20


def test_budget_bookkeeping_and_frames(setup):
    scene, fields, near, far, fns = setup
    reset, step = fns[False]
    s = reset(scene, fields, 1, start(far))
    assert s.frame.rgb.shape == (16, 16, 3) and s.frame.depth.dtype == jnp.float32
    for k in range(3):
        s = step(s, jnp.int32(FORWARD))
        assert int(s.actions) == min(k + 1, 3)
    # max_control_steps=60: done after 3 actions, not a success, standing robot did not fall
    assert bool(s.done) and not bool(s.success) and not bool(s.fell)
    assert int(s.control_steps) == 60 and float(s.path_length) < 0.1
    d0 = float(s.distance)
    s2 = step(s, jnp.int32(FORWARD))  # a done env is frozen
    assert int(s2.control_steps) == 60 and float(s2.distance) == d0 and int(s2.actions) == 3


def test_camera_mount_is_a_run_time_input(setup):
    """reset(..., cam_offset) renders from that mount through the same compiled reset: the frame is
    the renderer's at camera.camera_pose(trunk, mount), and it differs from the head's."""
    scene, fields, near, far, fns = setup
    reset, _ = fns[False]
    head = reset(scene, fields, 1, start(far))
    mast = reset(scene, fields, 1, start(far), camera.mount_offset("mast"))
    np.testing.assert_array_equal(np.asarray(mast.cam_offset), camera.MOUNTS["mast"])
    pos, quat = camera.camera_pose(mast.data.qpos[:3], mast.data.qpos[3:7], "mast")
    want = sim_jit(render.render, static_argnums=3)(scene, pos, quat, CAM)
    np.testing.assert_array_equal(np.asarray(mast.frame.depth), np.asarray(want.depth))
    np.testing.assert_array_equal(np.asarray(mast.frame.rgb), np.asarray(want.rgb))
    assert not np.array_equal(np.asarray(mast.frame.depth), np.asarray(head.frame.depth))


def test_stop_ends_subtasks_in_long_horizon_mode(setup):
    scene, fields, near, far, fns = setup
    reset, step = fns[True]
    s = reset(scene, fields, 2, start(near))
    s = step(s, jnp.int32(STOP))  # subtask 0 ends within D_s: success, robot does not move
    assert int(s.subtask) == 1 and bool(s.subtask_success[0]) and not bool(s.done)
    assert int(s.control_steps) == 0
    s = step(s, jnp.int32(STOP))  # the last subtask ends: episode done, all succeeded
    assert bool(s.done) and bool(s.success)
    s = reset(scene, fields, 2, start(far))
    s = step(s, jnp.int32(STOP))  # stopping far away fails the subtask
    assert not bool(s.subtask_success[0]) and float(s.subtask_ne[0]) > 3.0


def test_batched_step_equals_single(setup):
    scene, fields, near, far, fns = setup
    reset, step = fns[False]
    starts = jnp.stack([start(near), start(far)])
    # the batch of states is stacked from single resets (the batched reset runs inside every
    # closed-loop rollout, tests/eval/test_closed_loop.py; compiling it here costs ~18 s)
    singles = [reset(scene, fields, 1, st) for st in starts]
    sb = jax.tree.map(lambda *x: np.stack(x), *singles)  # on the host (eager jnp.stack: ~3 s of compiles)
    # sim_jit around the vmap: the batched step is compiled with the simulation programs' options
    # (an eager vmap of the jitted step would compile it as a plain nested jax.jit)
    sb = sim_jit(jax.vmap(lambda s: step(s, jnp.int32(FORWARD))))(sb)
    for i, st in enumerate(starts):
        s1 = step(reset(scene, fields, 1, st), jnp.int32(FORWARD))
        assert bool(sb.done[i]) == bool(s1.done) and bool(sb.success[i]) == bool(s1.success)
        np.testing.assert_allclose(np.asarray(sb.data.qpos[i]), np.asarray(s1.data.qpos), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(sb.frame.semantic[i]), np.asarray(s1.frame.semantic))
