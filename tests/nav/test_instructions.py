"""Segment tags from semantic frames and the template writer."""

import numpy as np
import pytest

from vln_jax.nav.instructions import (
    Target,
    TemplateWriter,
    colour_name,
    frame_tags,
    segment_tags,
    write_instruction,
)
from vln_jax.nav.splitting import FORWARD as F
from vln_jax.nav.splitting import LEFT as L
from vln_jax.nav.splitting import Segment
from vln_jax.world.catalog import CAT_FLOOR, CAT_WALL, CATEGORY_ID

REGIONS = ["bedroom_0", "hallway_1", "kitchen_2"]


def frame(*patches):
    """16x16 semantic frame: floor of region 0 everywhere, then (category, region, rows) patches."""
    sem = np.zeros((16, 16, 3), np.int32)
    sem[..., 0] = -1
    sem[..., 1] = CAT_FLOOR
    sem[..., 2] = 0
    for cat, reg, rows in patches:
        sem[rows, :, 1] = cat
        sem[rows, :, 2] = reg
    return sem


def test_frame_tags_drop_structure_and_small_blobs():
    sofa = CATEGORY_ID["sofa"]
    f = frame((sofa, 0, slice(0, 4)), (CAT_WALL, 1, slice(4, 8)))
    f[15, 0, 1] = CATEGORY_ID["bed"]  # one pixel: below MIN_PIXELS, ignored
    tags = frame_tags(f, REGIONS)
    assert "sofa" in tags and "wall" not in tags and "floor" not in tags and "bed" not in tags
    assert "bedroom_0" in tags and "hallway_1" in tags  # the wall pixels carry region 1


def test_segment_tags_rank_by_frames_then_pixels():
    sofa, chair, fridge = CATEGORY_ID["sofa"], CATEGORY_ID["chair"], CATEGORY_ID["fridge"]
    frames = np.stack([
        frame((sofa, 0, slice(0, 2))),  # t0: sofa (32 px), bedroom
        frame((sofa, 0, slice(0, 2)), (chair, 0, slice(2, 10))),  # t1: sofa, chair (128 px)
        frame((chair, 0, slice(2, 4))),  # t2: chair
        frame((fridge, 2, slice(0, 16))),  # t3: fridge, kitchen only
    ])
    segs = [Segment(0, 2, F), Segment(3, 3, L)]
    tags = segment_tags(frames, segs, REGIONS)
    # segment 0: bedroom in 3 frames, sofa in 2 (64 px), chair in 2 (160 px) -> chair before sofa
    assert tags[0] == ["bedroom_0", "chair", "sofa"]
    assert tags[1] == ["fridge", "kitchen_2"]


def test_template_writer_puts_target_last_and_varies():
    segs = [Segment(0, 3, F), Segment(4, 6, L), Segment(7, 12, F)]
    tags = [["bedroom_0", "bed"], ["sofa", "hallway_1"], ["kitchen_2", "fridge"]]
    tgt = Target("chair", "kitchen_2", (0.8, 0.1, 0.1))
    texts = {TemplateWriter().write(segs, tags, "bedroom_0", tgt, np.random.default_rng(s)) for s in range(20)}
    assert len(texts) > 3, "the grammar should vary"
    for t in texts:
        assert "red chair in the kitchen" in t and t.endswith("kitchen.")
        assert "left" in t and "bedroom" in t
    one = TemplateWriter().write(segs, tags, "bedroom_0", tgt, np.random.default_rng(0))
    assert one == TemplateWriter().write(segs, tags, "bedroom_0", tgt, np.random.default_rng(0))


def test_write_instruction_end_to_end_and_errors():
    sofa = CATEGORY_ID["sofa"]
    frames = np.stack([frame((sofa, 1, slice(0, 4)))] * 6)
    text, segs, tags = write_instruction([F, F, L, L, F, F], frames, REGIONS, "bedroom_0",
                                         Target("bed", "bedroom_0"), np.random.default_rng(1))
    assert text.endswith("bedroom.") and segs and len(tags) == len(segs)
    with pytest.raises(ValueError, match="segments"):
        TemplateWriter().write(segs, tags[:-1] if len(tags) > 1 else [], "bedroom_0", Target("bed", "bedroom_0"),
                               np.random.default_rng(0))
    assert colour_name((0.85, 0.15, 0.15)) == "red"
