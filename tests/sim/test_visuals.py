"""Visual pools: train and held-out tablecloths, lights and cameras are disjoint, and every
evaluation scenario that changes the visuals draws from the held-out side."""

from __future__ import annotations

import hashlib
import os

import mujoco
import numpy as np
import pytest
from PIL import Image

from tap_core.errors import SimError
from tap_core.sim import SCENARIOS, Perturbation, make_env, sample_visuals
from tap_core.sim import visuals as vis
from tap_core.sim.env import _load_spec
from tap_core.sim.perturb import level_perturbation

os.environ.setdefault("MUJOCO_GL", "egl")


def _sha(name: str) -> str:
    return hashlib.sha256(vis.texture_file(name).read_bytes()).hexdigest()


def _builtin_rgb(name: str) -> np.ndarray:
    """The texels MuJoCo generates for a builtin tablecloth."""
    spec = _load_spec()
    Perturbation(tablecloth=name).edit_spec(spec)
    model = spec.compile()
    t = model.texture("cloth").id
    w, h, c = model.tex_width[t], model.tex_height[t], model.tex_nchannel[t]
    adr = model.tex_adr[t]
    return model.tex_data[adr:adr + w * h * c].reshape(h, w, c)[..., :3]


def _pool_rgb(name: str) -> np.ndarray:
    return vis.load_texture(name) if vis.is_image(name) else _builtin_rgb(name)


def test_texture_pools_are_disjoint_small_files_from_the_recorded_generator() -> None:
    assert len(vis.TRAIN_TEXTURES) >= 12 and len(vis.HELD_OUT_TEXTURES) >= 6
    train = {_sha(n) for n in vis.TRAIN_TEXTURES}
    held = {_sha(n) for n in vis.HELD_OUT_TEXTURES if vis.is_image(n)}
    assert len(train) == len(vis.TRAIN_TEXTURES)  # no duplicate inside a pool either
    assert len(held) >= 6 and not train & held
    manifest = vis.texture_manifest()
    assert manifest["seed"] == 0 and manifest["script"] == "scripts/make_textures.py"
    by_name = {row["name"]: row for row in manifest["textures"]}
    for name in [*vis.TRAIN_TEXTURES, *(n for n in vis.HELD_OUT_TEXTURES if vis.is_image(n))]:
        assert by_name[name]["sha256"] == _sha(name)  # the files are the script's output
        assert by_name[name]["pool"] == name.split("/")[0]
        assert vis.texture_file(name).stat().st_size <= 30_000


def test_train_textures_lie_inside_the_train_colour_box_and_held_out_ones_outside() -> None:
    for name in vis.TRAIN_TEXTURES:
        assert vis.in_train_texture_range(_pool_rgb(name)), name
    for name in vis.HELD_OUT_TEXTURES:  # the packaged ones and MuJoCo's builtin cloths
        assert not vis.in_train_texture_range(_pool_rgb(name)), name


def test_lighting_pools_do_not_overlap() -> None:
    (t_lo, t_hi), = vis.TRAIN_LIGHTING.intensity
    for lo, hi in vis.HELD_OUT_LIGHTING.intensity:
        assert hi < t_lo or lo > t_hi
    assert vis.HELD_OUT_LIGHTING.tilt_deg[0] > vis.TRAIN_LIGHTING.tilt_deg[1]
    assert vis.HELD_OUT_LIGHTING.color_min[1] < vis.TRAIN_LIGHTING.color_min[0]
    rng = np.random.default_rng(0)
    for _ in range(200):
        train, held = vis.TRAIN_LIGHTING.sample(rng), vis.HELD_OUT_LIGHTING.sample(rng)
        args = lambda d: (d["light_intensity"], d["light_direction"], d["light_color"])  # noqa: E731
        assert vis.TRAIN_LIGHTING.contains(*args(train))
        assert not vis.TRAIN_LIGHTING.contains(*args(held))
        assert vis.HELD_OUT_LIGHTING.contains(*args(held))
    # the standard light is a member of the train pool; every lighting level is not
    assert vis.TRAIN_LIGHTING.contains(1.0, (0, 0, -1), (1, 1, 1))
    for k in range(1, 6):
        for variant in (0, 1):
            p = level_perturbation("lighting", k, variant)
            assert not vis.TRAIN_LIGHTING.contains(p.light_intensity, p.light_direction,
                                                   p.light_color)


def _camera(p: Perturbation) -> tuple[float, float, float, float]:
    return p.camera_azimuth, p.camera_elevation, p.camera_distance, p.camera_roll


def test_camera_jitter_is_small_and_every_evaluated_shift_lies_outside_it() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        assert vis.in_train_camera(**{k.removeprefix("camera_"): v for k, v in
                                      vis.sample_train_camera(rng).items()})
        assert not vis.in_train_camera(**{k.removeprefix("camera_"): v for k, v in
                                          vis.sample_held_out_camera(rng).items()})
    assert vis.in_train_camera(*vis.STANDARD_CAMERA)
    az, el, dist, roll = vis.TRAIN_CAMERA_JITTER
    assert az <= 3 and el <= 3 and roll <= 3 and dist * 0.64 <= 0.025  # degrees, ~2 cm
    for p in SCENARIOS["viewpoint"].variants:
        assert not vis.in_train_camera(*_camera(p)), p
    for p in SCENARIOS["background"].variants:
        assert p.tablecloth in vis.HELD_OUT_TEXTURES and p.tablecloth not in vis.TRAIN_TEXTURES
    for a in range(-30, 31, 5):  # `--sweep camera.azimuth=-30:30:5` beyond the jitter
        assert vis.in_train_camera(a, 0, 1, 0) == (abs(a) <= az)
    for k in range(1, 6):
        for variant in (0, 1):
            assert not vis.in_train_camera(*_camera(level_perturbation("camera", k, variant)))


def test_sample_visuals_gives_valid_perturbations_from_the_named_pool() -> None:
    assert vis.sample_visuals("standard", np.random.default_rng(0)).perturbation_kwargs() == {
        k: getattr(Perturbation(), k) for k in vis.Visuals().perturbation_kwargs()}
    for pool, cloths in (("train", vis.TRAIN_TEXTURES), ("held_out", vis.HELD_OUT_TEXTURES)):
        draws = [sample_visuals(pool, np.random.default_rng(s)) for s in range(20)]
        assert all(d.tablecloth in cloths and d.pool == pool for d in draws)
        assert len({d.tablecloth for d in draws}) > 3  # the pool is used, not one member
        for d in draws[:3]:
            Perturbation(**d.perturbation_kwargs())  # valid
            assert d.meta()["pool"] == pool
    with pytest.raises(SimError, match="unknown visual pool"):
        sample_visuals("sunset", np.random.default_rng(0))


def test_a_users_table_photo_is_a_tablecloth(tmp_path) -> None:
    photo = np.zeros((40, 60, 3), np.uint8)
    photo[:, :30] = (200, 30, 30)
    photo[:, 30:] = (30, 30, 200)
    paths = [tmp_path / "table.png", tmp_path / "table.jpg"]
    for path in paths:
        Image.fromarray(photo).save(path)
    plain = make_env("put_carrot_on_plate", seed=0)
    base = plain.reset().rgb
    plain.close()
    for path in paths:
        assert vis.load_texture(str(path)).shape == (40, 60, 3)
        env = make_env("put_carrot_on_plate", Perturbation(tablecloth=str(path)), seed=0)
        rgb = env.reset().rgb
        model = env.model
        t = model.texture("cloth").id
        assert (model.tex_width[t], model.tex_height[t]) == (60, 40)
        env.close()
        assert np.abs(rgb.astype(int) - base).mean() > 5  # the table looks different


def test_bad_tablecloth_images_fail_by_name(tmp_path) -> None:
    missing = tmp_path / "nope.png"
    with pytest.raises(SimError, match="nope.png.*does not exist"):
        Perturbation(tablecloth=str(missing))
    garbage = tmp_path / "broken.jpg"
    garbage.write_bytes(b"not an image")
    with pytest.raises(SimError, match="broken.jpg.*cannot be read"):
        Perturbation(tablecloth=str(garbage))
    with pytest.raises(SimError, match="must be a .png"):
        Perturbation(tablecloth=str(tmp_path / "table.gif"))
    with pytest.raises(SimError, match="unknown tablecloth 'plaid'"):
        Perturbation(tablecloth="plaid")


def test_standard_scene_is_untouched_by_the_pools() -> None:
    """The standard scenario compiles no cloth texture and keeps the base camera and light."""
    env = make_env("put_carrot_on_plate", seed=0)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_TEXTURE, "cloth") == -1
    env.close()
