"""Config dataclasses: presets, overrides (--key value and key=value), JSON round trip, errors."""

import json

import pytest

from vln_jax.config import (
    CameraConfig,
    ConfigError,
    WorldConfig,
    apply_overrides,
    from_dict,
    preset,
    to_json,
)


def test_overrides_both_syntaxes_and_types():
    cfg = apply_overrides(
        preset("paper"),
        ["--camera.width", "64", "camera.mount=mast", "scene.room_types=bedroom,office"],
    )
    assert cfg.camera.width == 64 and cfg.camera.mount == "mast"
    assert cfg.scene.room_types == ("bedroom", "office")
    assert preset("paper").camera.width == 224, "presets must not be mutated"


def test_json_round_trip():
    cfg = apply_overrides(WorldConfig(), ["physics.n_proxies=6"])
    back = from_dict(WorldConfig, json.loads(to_json(cfg)))
    assert back == cfg


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["camera.width=0"], r"camera.width=0: must be an integer \[1, 4096\]"),
        (["camera.mount=tail"], "camera.mount"),
        (["camera.fov_deg=nan"], "camera.fov_deg"),
        (["camera.nope=3"], "unknown config key"),
        (["--camera.width"], "missing value"),
        (["camera.width=abc"], "must be an integer"),
        (["geodesic.cell_size=-1"], "geodesic.cell_size"),
        (["physics.substeps=0"], "physics.substeps"),
    ],
)
def test_bad_values_name_the_field(argv, msg):
    with pytest.raises(ConfigError, match=msg):
        apply_overrides(WorldConfig(), argv)


def test_unknown_preset_and_frozen():
    with pytest.raises(ConfigError, match="preset"):
        preset("huge")
    with pytest.raises(AttributeError):
        CameraConfig().width = 3  # type: ignore[misc]
