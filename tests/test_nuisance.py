"""Nuisance factors: registry, spec resolution, isolation of streams, and what each factor may touch.

Renders are 64 x 64 of the default scene at its reset pose.
"""

import json

import cv2
import mujoco
import numpy as np
import pytest

import generators.nuisance as nz
from generators import corruptions
from generators.seeding import stream
from sim.recorder import kinematics_columns
from sim.render import Renderer
from sim.scene import ECM, PSMS, SceneConfig, SurgicalScene

SIZE = 64
SEED = 5
VISUAL_PARAMETRIC = [n for n, f in nz.FACTORS.items() if f.kind in ("parametric", "dynamic")]
STRUCTURAL = [n for n, f in nz.FACTORS.items() if f.kind == "structural"]
IMAGE = [n for n, f in nz.FACTORS.items() if f.kind == "image"]
FRAME = 7  # frame index at which dynamic factors are looked at


@pytest.fixture(scope="module")
def scene():
    return SurgicalScene()


@pytest.fixture(scope="module")
def renderer(scene):
    with Renderer(scene, SIZE, SIZE) as r:
        yield r


@pytest.fixture(scope="module")
def nominal(scene, renderer):
    return renderer.render()


def at_severity(name, s, seed=SEED):
    return nz.resolve({name: {"severity": s}}, seed)


def render_with(scene, renderer, values, frame=FRAME):
    """Render `scene` with parametric and dynamic `values`, then restore the nominal model."""
    nz.apply_parametric(scene, values)
    nz.on_frame(scene, values, SEED, frame)
    try:
        return renderer.render(), renderer.camera_K(), renderer.camera_T_world()
    finally:
        nz.apply_parametric(scene, {})


# -- registry --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", nz.FACTORS)
def test_levels_are_valid_and_move_monotonically_away_from_nominal(name):
    f = nz.FACTORS[name]
    levels = nz.sweep_levels(name)
    assert len(levels) == 5 and nz.validate_levels(name, levels) == levels
    assert f.is_nominal(f.default) and not f.is_nominal(levels[0])
    dist = np.array([f.distance(f.default)] + [f.distance(v) for v in levels])
    assert np.all(np.diff(dist, axis=0) >= 0) and dist[-1].sum() > dist[1].sum()
    json.dumps(levels)
    for seed in range(40):  # the distribution stays within the valid range
        f.check(f.sampler(np.random.default_rng(seed)))


def test_module_docstring_table_matches_the_registry():
    rows = {}
    for line in nz.__doc__.splitlines():
        cells = [c for c in line.split("  ") if c.strip()]
        if cells and cells[0].strip() in nz.FACTORS:
            rows[cells[0].strip()] = [c.strip() for c in cells]
    assert set(rows) == set(nz.FACTORS)
    for name, (_, kind, unit, nominal, levels, random) in rows.items():
        f = nz.FACTORS[name]
        assert (kind, unit) == (f.kind, f.unit), name
        assert [float(x) for x in nominal.split(",")] == list(np.atleast_1d(np.asarray(f.default, float))), name
        if not f.components:
            assert [float(x) for x in levels.split()] == [float(v) for v in f.levels], name
            assert random == str(f.sampler), name
        assert f"``{name}``" in nz.__doc__ or name.startswith("image."), f"{name} has no meaning entry"


# -- resolving specs -------------------------------------------------------------------------------

def test_resolve_is_deterministic_json_and_complete():
    a = nz.resolve({"*": "random"}, 11)
    assert a == nz.resolve({"*": "random"}, 11) and a != nz.resolve({"*": "random"}, 12)
    assert list(a) == list(nz.FACTORS)
    assert json.loads(json.dumps(a)) == a
    nominal = nz.resolve(None, 11)
    flat = nz.flatten(nominal)
    for name, f in nz.FACTORS.items():
        param = [flat[f"{name}.{c}"] for c in f.components] if f.components else flat[name]
        assert f.is_nominal(param) and (f"{name}.variant" in flat) == f.variant
    assert nz.resolve({}, 11) == nominal == nz.resolve({"*": "default"}, 11)
    assert nz.resolve({"*": {"severity": 2}}, 3)["image.jpeg"] == 30


@pytest.mark.parametrize("name", nz.FACTORS)
def test_changing_one_factor_leaves_every_other_value_bit_identical(name):
    base = nz.resolve({"*": "random"}, 21)
    for entry in ("default", {"severity": 4}, nz.sweep_levels(name)[1]):
        other = nz.resolve({"*": "random", name: entry}, 21)
        assert {k: v for k, v in other.items() if k != name} == {k: v for k, v in base.items() if k != name}
    if nz.FACTORS[name].variant:  # the layout of a variant factor stays the episode's across levels
        assert other[name][-1] == base[name][-1]


def test_resolve_entries_and_flatten():
    v = nz.resolve({"light.intensity": 0.5, "camera.pose": [2, 1.5, 7], "light.direction": 12,
                    "image.jpeg": 40.0, "tissue.color": (1.0, 0.1, -0.1), "kinematics.bias": {"severity": 5}}, 0)
    assert v["light.intensity"] == 0.5 and v["image.jpeg"] == 40 and isinstance(v["image.jpeg"], int)
    assert v["camera.pose"] == [2.0, 1.5, 7] and v["kinematics.bias"] == 24.0
    assert v["light.direction"][0] == 12.0 and isinstance(v["light.direction"][1], int)
    flat = nz.flatten(v)
    assert flat["camera.pose.translation"] == 2.0 and flat["camera.pose.variant"] == 7
    assert flat["tissue.color.hue"] == 1.0 and flat["light.direction"] == 12.0 and flat["image.jpeg"] == 40
    assert all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat.values())
    assert len(flat) == sum(f.size + f.variant for f in nz.FACTORS.values())


@pytest.mark.parametrize("spec, match", [
    ({"light.intensty": 0.5}, r"unknown nuisance factor 'light.intensty': did you mean 'light.intensity'\?"),
    ({"foo": "random"}, r"unknown nuisance factor 'foo': known factors: light.intensity"),
    ({"image.blur": {"severity": 0}}, r"'image.blur': severity must be an integer 1..5, got 0"),
    ({"image.blur": {"severity": 6}}, r"'image.blur': severity must be an integer 1..5, got 6"),
    ({"image.blur": {"severity": "3"}}, r"'image.blur': severity must be an integer"),
    ({"image.blur": {"severity": True}}, r"'image.blur': severity must be an integer"),
    ({"image.blur": {"level": 2}}, r"'image.blur': a mapping entry is \{'severity': 1..5\}"),
    ({"image.blur": "blurry"}, r"'image.blur': unknown entry 'blurry'; use 'default', 'random'"),
    ({"image.blur": -1.0}, r"'image.blur': -1.0 is outside its valid range \[0, 40\] px @ 256"),
    ({"image.blur": [1.0]}, r"'image.blur': expects a number"),
    ({"image.blur": None}, r"'image.blur': expects a number"),
    ({"image.jpeg": 55.5}, r"'image.jpeg': expects an integer"),
    ({"light.intensity": float("nan")}, r"'light.intensity': nan is outside its valid range"),
    ({"camera.motion": [1.0]}, r"'camera.motion': expects a list of 2 numbers \(translation, rotation"),
    ({"camera.motion": [1.0, "a"]}, r"'camera.motion' \(rotation\): expects a number"),
    ({"camera.pose": [1.0, 1.0, -3]}, r"'camera.pose': the variant id \(last element\) must be an integer"),
    ({"camera.pose": [1.0]}, r"'camera.pose': expects a list of 2 numbers .*or \[parameter..., variant id\]"),
    ({"*": "all"}, r"nuisance spec '\*' must be 'default', 'random'"),
    ({"*": {"severity": 9}}, r"nuisance spec '\*': severity must be an integer 1..5, got 9"),
])
def test_bad_specs_are_one_line_errors_naming_the_factor(spec, match):
    with pytest.raises(ValueError, match=match) as e:
        nz.resolve(spec, 0)
    assert "\n" not in str(e.value)


def test_bad_seeds_levels_and_frame_indices_are_clear_errors():
    with pytest.raises(ValueError, match="a nuisance spec is a mapping"):
        nz.resolve(["image.blur"], 0)
    with pytest.raises(ValueError, match="non-negative integers"):
        nz.resolve(None, -1)
    with pytest.raises(ValueError, match=r"level 2 of 'image.noise': .* outside its valid range \[0, 128\]"):
        nz.validate_levels("image.noise", [4.0, 200.0])
    with pytest.raises(ValueError, match="non-empty list"):
        nz.validate_levels("image.noise", [])
    with pytest.raises(ValueError, match="unknown nuisance factor"):
        nz.sweep_levels("image.nois")
    with pytest.raises(ValueError, match="frame indices"):
        nz.frame_rng(0, "image.noise", -2)
    with pytest.raises(ValueError, match="carries its variant id"):
        nz.apply_structural(SceneConfig(), {"tissue.texture": 2.0})


def test_frame_rng_is_the_named_stream():
    a = nz.frame_rng(3, "image.noise", 4).normal(size=4)
    np.testing.assert_array_equal(a, stream(3, "nuisance.image.noise.frame4").normal(size=4))
    assert not np.array_equal(a, nz.frame_rng(3, "image.noise", 5).normal(size=4))
    assert not np.array_equal(a, nz.frame_rng(3, "image.haze", 4).normal(size=4))


# -- scene factors ---------------------------------------------------------------------------------

def model_fields(scene):
    """Copies of every model field a visual factor may write."""
    m = scene.model
    out = {f: getattr(m, f).copy() for f in ("light_active", "light_pos", "light_dir", "light_diffuse",
                                             "light_specular", "light_ambient", "cam_pos", "cam_quat", "cam_fovy",
                                             "mat_rgba", "mat_specular")}
    out.update({f"headlight.{f}": getattr(m.vis.headlight, f).copy() for f in ("ambient", "diffuse", "specular")})
    return out


def test_nominal_values_change_nothing(scene, renderer, nominal):
    values = nz.resolve(None, SEED)
    cfg = SceneConfig()
    assert nz.apply_structural(cfg, values) == cfg
    before = model_fields(scene)
    frame, _, _ = render_with(scene, renderer, values)
    for k, v in model_fields(scene).items():
        np.testing.assert_array_equal(v, before[k], err_msg=k)
    for k in nominal:
        np.testing.assert_array_equal(frame[k], nominal[k])
    np.testing.assert_array_equal(nz.corrupt_image(nominal["rgb"], values, SEED, 3), nominal["rgb"])
    kin = np.random.default_rng(0).normal(size=(5, len(kinematics_columns()))).astype(np.float32)
    np.testing.assert_array_equal(nz.corrupt_kinematics(kin, kinematics_columns(), values, SEED), kin)


@pytest.mark.parametrize("name", VISUAL_PARAMETRIC)
def test_parametric_factor_changes_rgb_and_only_camera_factors_change_geometry(scene, renderer, nominal, name):
    values = at_severity(name, 3)
    frame, _, _ = render_with(scene, renderer, values)
    assert np.any(frame["rgb"] != nominal["rgb"])
    if name.startswith("camera."):
        assert np.any(frame["mask"] != nominal["mask"]) and np.any(frame["depth"] != nominal["depth"])
    else:
        np.testing.assert_array_equal(frame["mask"], nominal["mask"])
        np.testing.assert_array_equal(frame["depth"], nominal["depth"])
    again, _, _ = render_with(scene, renderer, values)  # deterministic, and the restore is exact
    np.testing.assert_array_equal(again["rgb"], frame["rgb"])
    np.testing.assert_array_equal(renderer.render()["rgb"], nominal["rgb"])


@pytest.mark.parametrize("name", STRUCTURAL)
def test_structural_factor_changes_rgb_but_not_mask_or_depth(nominal, name):
    cfg = nz.apply_structural(SceneConfig(), at_severity(name, 3))
    assert cfg != SceneConfig() and cfg.replace(tissue_texture=SceneConfig().tissue_texture) == SceneConfig()
    with Renderer(SurgicalScene(cfg), SIZE, SIZE) as r:
        frame = r.render()
    assert np.any(frame["rgb"] != nominal["rgb"])
    np.testing.assert_array_equal(frame["mask"], nominal["mask"])
    np.testing.assert_array_equal(frame["depth"], nominal["depth"])


def test_light_count_needs_enough_light_slots():
    scene = SurgicalScene(SceneConfig(extra_lights=1))
    nz.apply_parametric(scene, {"light.count": [1, 0]})
    with pytest.raises(ValueError, match="'light.count': 2 lights need 2 light slots, the scene has 1"):
        nz.apply_parametric(scene, {"light.count": [2, 0]})


def test_color_temperature_gain_keeps_luminance():
    np.testing.assert_allclose(nz.color_temperature_gain(nz.NOMINAL_COLOR_TEMPERATURE), 1.0)
    warm, cold = nz.color_temperature_gain(3000.0), nz.color_temperature_gain(9000.0)
    assert warm[0] > warm[2] and cold[2] > cold[0]
    for g in (warm, cold):
        assert g @ [0.2126, 0.7152, 0.0722] == pytest.approx(1.0)


CAMERA_SPECS = {
    "pose": {"camera.pose": {"severity": 5}},
    "fov": {"camera.fov": {"severity": 5}},
    "motion": {"camera.motion": {"severity": 5}},
    "all": {"camera.pose": {"severity": 3}, "camera.fov": {"severity": 3}, "camera.motion": {"severity": 3}},
}


@pytest.mark.parametrize("spec", CAMERA_SPECS.values(), ids=CAMERA_SPECS)
def test_camera_factors_keep_the_projection_contract(scene, renderer, nominal, spec):
    """(u, v) = (K (T [p, 1])[:3]) / z with the recorded K and T of the changed camera: tooltips land
    on their own instrument's mask, and every tissue pixel back-projects onto the pad's top surface.
    The endoscope arm itself does not move."""
    K0, T0 = renderer.camera_K(), renderer.camera_T_world()
    tip0 = scene.tooltip_pose(ECM)[0]
    qpos0 = scene.data.qpos.copy()
    frame, K, T = render_with(scene, renderer, nz.resolve(spec, SEED))
    assert not (np.array_equal(K, K0) and np.array_equal(T, T0))
    np.testing.assert_array_equal(scene.tooltip_pose(ECM)[0], tip0)
    np.testing.assert_array_equal(scene.data.qpos, qpos0)
    for cls, arm in ((2, "psm_left"), (3, "psm_right")):
        p, _ = scene.tooltip_pose(arm)
        pc = T[:3, :3] @ p + T[:3, 3]
        u, v = (K @ pc)[:2] / pc[2]
        iu, iv = int(round(u)), int(round(v))
        assert 1 <= iu < SIZE - 1 and 1 <= iv < SIZE - 1
        win = (slice(iv - 1, iv + 2), slice(iu - 1, iu + 2))
        assert np.any(frame["mask"][win] == cls), f"{arm} tooltip at ({u:.1f}, {v:.1f}) is not on its mask"
        assert np.min(np.abs(frame["depth"][win][frame["mask"][win] == cls] - pc[2])) < 0.004

    def pad_heights(K, T):
        vv, uu = np.nonzero(frame["mask"] == 1)
        z = frame["depth"][vv, uu].astype(float)
        pc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], axis=1)
        pw = (pc - T[:3, 3]) @ T[:3, :3]
        sx, sy, _ = SceneConfig().tissue_size
        inner = (np.abs(pw[:, 0]) < sx / 2 - 1e-3) & (np.abs(pw[:, 1]) < sy / 2 - 1e-3)  # not the pad's sides
        assert inner.sum() > 300
        return np.abs(pw[inner, 2])

    assert pad_heights(K, T).max() < 3e-4            # the seam and stitch markers stand 0.1-0.2 mm proud
    assert pad_heights(K0, T0).max() > 2e-3          # the nominal camera would not explain this image


def test_camera_motion_is_smooth_bounded_and_deterministic(scene):
    peak = (2.0, 3.0)
    def rng():  # what on_frame passes: the effect child of the factor's stream
        return stream(SEED, "nuisance.camera.motion").spawn(2)[1]

    offs = np.array([np.concatenate(nz.camera_motion_offset(peak, k, rng())) for k in range(300)])
    np.testing.assert_array_equal(offs[17], np.concatenate(nz.camera_motion_offset(peak, 17, rng())))
    assert np.all(np.abs(offs[:, :3]) <= peak[0]) and np.all(np.abs(offs[:, 3:]) <= peak[1])
    assert np.all(offs[:, 2] <= 0)  # never behind the scope tip
    assert np.abs(np.diff(offs, axis=0)).max() < 0.6 * max(peak)  # smooth from frame to frame
    assert offs.std(axis=0).min() > 0.1

    values = nz.resolve({"camera.motion": list(peak)}, SEED)
    nz.apply_parametric(scene, values)
    poses = []
    for k in (3, 4, 3):
        nz.on_frame(scene, values, SEED, k)
        poses.append(scene.data.cam_xpos[scene.camera_id].copy())
    nz.apply_parametric(scene, {})
    np.testing.assert_array_equal(poses[0], poses[2])
    assert not np.array_equal(poses[0], poses[1])


def test_appearance_factors_do_not_change_physics():
    """Stepping 1 s with identical controls gives bit-identical states with every parametric and
    dynamic factor applied (and rendered every 10 steps) and without."""
    plain, dressed = SurgicalScene(), SurgicalScene()
    values = nz.resolve({n: {"severity": 4} for n in VISUAL_PARAMETRIC}, SEED)
    nz.apply_parametric(dressed, values)
    rng = np.random.default_rng(3)
    with Renderer(dressed, SIZE, SIZE) as r:
        for frame in range(50):
            if frame % 10 == 0:
                for arm in PSMS:
                    a = plain.arms[arm]
                    q = np.clip(plain.home[arm] + rng.normal(0, 0.05, len(a.joints)), a.lower, a.upper)
                    for s in (plain, dressed):
                        s.set_joint_targets(arm, q)
            nz.on_frame(dressed, values, SEED, frame)
            r.render()
            for s in (plain, dressed):
                s.step(10)
    assert plain.time == pytest.approx(1.0)
    for field in ("qpos", "qvel", "act", "ctrl", "site_xpos"):
        np.testing.assert_array_equal(getattr(dressed.data, field), getattr(plain.data, field), err_msg=field)


# -- image factors ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", IMAGE)
def test_image_factor_is_deterministic_per_frame_and_grows_with_severity(nominal, name):
    rgb = nominal["rgb"]
    out = nz.corrupt_image(rgb, at_severity(name, 3), SEED, 2)
    assert out.dtype == np.uint8 and out.shape == rgb.shape and np.any(out != rgb)
    np.testing.assert_array_equal(out, nz.corrupt_image(rgb, at_severity(name, 3), SEED, 2))
    value = nz.sweep_levels(name)[2]
    np.testing.assert_array_equal(out, nz.FACTORS[name].corrupt(rgb, value, nz.frame_rng(SEED, name, 2)))
    # severities are specified at 256 px (sub-pixel blurs vanish at 64 px): compare them there
    ref = cv2.resize(rgb, (corruptions.REFERENCE_SIZE, corruptions.REFERENCE_SIZE), interpolation=cv2.INTER_LINEAR)
    err = [np.abs(nz.corrupt_image(ref, at_severity(name, s), SEED, 2).astype(float) - ref).mean()
           for s in range(1, 6)]
    assert err[0] > 0 and np.all(np.diff(err) > 0), err


def test_image_randomness_changes_per_frame_and_corruptions_check_their_input(nominal):
    rgb = nominal["rgb"]
    values = nz.resolve({"image.noise": {"severity": 3}, "image.glare": {"severity": 3}}, SEED)
    assert not np.array_equal(nz.corrupt_image(rgb, values, SEED, 0), nz.corrupt_image(rgb, values, SEED, 1))
    with pytest.raises(ValueError, match=r"RGB frame \(H, W, 3\) uint8, got float32"):
        nz.corrupt_image(rgb.astype(np.float32), values, SEED, 0)


def test_pixel_sizes_scale_with_the_image():
    """A blur of sigma px at 256 px is sigma / 4 px at 64 px: blurring then downsampling commutes."""
    img = np.zeros((256, 256, 3), np.uint8)
    img[96:160, 96:160] = 255
    big = corruptions.gaussian_blur(img, 8.0, None)
    small = corruptions.gaussian_blur(img[::4, ::4].copy(), 8.0, None)
    profile_big = big[128, ::4, 0].astype(float)
    assert np.abs(small[32, :, 0].astype(float) - profile_big).max() < 25
    k = corruptions.motion_kernel(5.0, 0.3)
    assert k.shape == (7, 7) and k.sum() == pytest.approx(1.0)


# -- kinematic factors -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def kinematics():
    """A long synthetic recording with valid rotations, in the recorder's column layout."""
    from scipy.spatial.transform import Rotation

    columns = kinematics_columns()
    rng = np.random.default_rng(0)
    kin = rng.normal(0, 0.02, (3000, len(columns)))
    for arm in PSMS:
        cols = [columns.index(f"{arm}.rot_{i}{j}") for i in (1, 2, 3) for j in (1, 2, 3)]
        kin[:, cols] = Rotation.random(len(kin), random_state=1).as_matrix().reshape(-1, 9)
    return kin.astype(np.float32), columns


def blocks(columns):
    return corruptions.psm_blocks(columns)


def relative_rotations(kin, out, rot_cols):
    R0 = kin[:, rot_cols].reshape(-1, 3, 3).astype(float)
    R1 = out[:, rot_cols].reshape(-1, 3, 3).astype(float)
    return np.einsum("tji,tjk->tik", R0, R1)  # R0^T R1


def test_kinematics_noise_has_the_requested_std_on_psm_columns_only(kinematics):
    from scipy.spatial.transform import Rotation

    kin, columns = kinematics
    out = nz.corrupt_kinematics(kin, columns, nz.resolve({"kinematics.noise": 0.5}, SEED), SEED)
    assert out.dtype == np.float32 and out.shape == kin.shape
    psm = np.concatenate([np.concatenate(list(b.values())) for b in blocks(columns)])
    others = np.setdiff1d(np.arange(len(columns)), psm)
    np.testing.assert_array_equal(out[:, others], kin[:, others])
    assert [c for c in np.array(columns)[others] if c.startswith("psm_") and ".q." not in c] == \
        ["psm_left.gripper_angle", "psm_right.gripper_angle"]
    for b in blocks(columns):
        d = out.astype(float) - kin
        assert np.std(d[:, b["pos"]]) == pytest.approx(0.5e-3, rel=0.05)
        assert np.std(d[:, b["vel"]]) == pytest.approx(5e-3, rel=0.05)
        assert np.std(d[:, b["angvel"]]) == pytest.approx(np.deg2rad(5.0), rel=0.05)
        dR = relative_rotations(kin, out, b["rot"])
        assert np.std(Rotation.from_matrix(dR).as_rotvec()) == pytest.approx(np.deg2rad(0.5), rel=0.05)
        R = out[:, b["rot"]].reshape(-1, 3, 3).astype(float)
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    again = nz.corrupt_kinematics(kin, columns, nz.resolve({"kinematics.noise": 0.5}, SEED), SEED)
    np.testing.assert_array_equal(out, again)


def test_kinematics_bias_is_constant_over_time(kinematics):
    kin, columns = kinematics
    out = nz.corrupt_kinematics(kin, columns, nz.resolve({"kinematics.bias": 4.0}, SEED), SEED)
    psm = np.concatenate([np.concatenate(list(b.values())) for b in blocks(columns)])
    others = np.setdiff1d(np.arange(len(columns)), psm)
    np.testing.assert_array_equal(out[:, others], kin[:, others])
    offsets = []
    for b in blocks(columns):
        d = out[:, b["pos"]].astype(float) - kin[:, b["pos"]]
        np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-7)
        assert np.linalg.norm(d[0]) == pytest.approx(4e-3, rel=1e-3)
        dR = relative_rotations(kin, out, b["rot"])
        np.testing.assert_allclose(dR, np.broadcast_to(dR[0], dR.shape), atol=1e-5)
        assert np.degrees(np.arccos((np.trace(dR[0]) - 1) / 2)) == pytest.approx(4.0, rel=1e-3)
        np.testing.assert_array_equal(out[:, b["vel"]], kin[:, b["vel"]])
        offsets.append(d[0])
    assert not np.allclose(offsets[0], offsets[1])  # each arm has its own offset


def test_surgeon_variation_draws_the_trials_style_from_its_own_stream():
    from generators.episode import episode_setup
    from generators.spec import DatasetSpec, plan_episodes
    from generators.styles import SURGEONS

    base = SURGEONS["surgeon_a"]
    assert nz.apply_style(base, nz.resolve(None, SEED), SEED) is base  # nominal: the surgeon's own style
    values = nz.resolve({"surgeon.variation": 1.0}, SEED)
    style = nz.apply_style(base, values, SEED)
    assert style == base.varied(stream(SEED, "nuisance.surgeon.variation").spawn(2)[1], 1.0) != base
    assert nz.apply_style(base, nz.resolve({"surgeon.variation": 1.0}, SEED + 1), SEED + 1) != style
    assert nz.flatten(values)["surgeon.variation"] == 1.0 and nz.sweep_levels("surgeon.variation")[-1] == 1.0
    spec = DatasetSpec.from_dict({"name": "v", "trials": {"surgeons": ["surgeon_a"], "techniques": ["left_to_right"]},
                                  "image": {"modalities": []}, "nuisance": {"surgeon.variation": 1.0}})
    plan = plan_episodes(spec)[0]
    task, _ = episode_setup(spec, plan)
    assert task.surgeon_style() == nz.apply_style(base, plan.nuisance, plan.seed)
    assert set(task.style) <= set(base.to_dict()) and "reach" in task.style


def test_kinematics_need_the_psm_columns():
    with pytest.raises(ValueError, match=r"kinematics lack the PSM columns \['psm_left.pos_x'"):
        nz.corrupt_kinematics(np.zeros((3, 2)), ["a", "b"], nz.resolve({"kinematics.noise": 1.0}, 0), 0)
    with pytest.raises(ValueError, match=r"must be \(T, 2\)"):
        nz.corrupt_kinematics(np.zeros((3, 4)), ["a", "b"], nz.resolve(None, 0), 0)


def test_parametric_factors_write_only_the_model_fields_they_own(scene):
    """Every visual factor at once leaves the physics-relevant model untouched and is exactly undone."""
    physics = {f: getattr(scene.model, f).copy()
               for f in ("body_mass", "geom_size", "geom_friction", "dof_damping", "actuator_gainprm", "jnt_range")}
    nz.apply_parametric(scene, nz.resolve({n: {"severity": 5} for n in VISUAL_PARAMETRIC}, SEED))
    for f, v in physics.items():
        np.testing.assert_array_equal(getattr(scene.model, f), v, err_msg=f)
    assert scene.model.light_active[[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_LIGHT, f"light_{k}")
                                     for k in range(4)]].all()
    before_restore = model_fields(scene)
    nz.apply_parametric(scene, {})
    changed = [k for k, v in model_fields(scene).items() if not np.array_equal(v, before_restore[k])]
    assert {"light_active", "cam_pos", "cam_fovy", "mat_rgba", "light_diffuse"} <= set(changed)


def test_windowed_glare_matches_full_frame_spots_and_vignette_gain_is_cached_read_only():
    rng = np.random.default_rng(4)
    rgb = cv2.resize(rng.integers(0, 256, (6, 6, 3), dtype=np.uint8), (96, 80), interpolation=cv2.INTER_CUBIC)
    out = corruptions.glare(rgb, 0.8, np.random.default_rng(9))
    # The same draws, with every spot evaluated over the whole frame.
    g = np.random.default_rng(9)
    h, w = rgb.shape[:2]
    n = int(g.integers(corruptions._GLARE_SPOTS[0], corruptions._GLARE_SPOTS[1] + 1))
    luminance = np.clip(np.rint(rgb.astype(np.float64) @ corruptions._LUMA.astype(np.float64)), 0, 255).ravel()
    p = (luminance / 255.0) ** 4 + 1e-6
    centres = np.searchsorted(np.cumsum(p / p.sum()), g.random(n), side="right")
    radii = g.uniform(*corruptions._GLARE_RADIUS, n) * min(h, w)
    yy, xx = np.mgrid[0:h, 0:w]
    spots = sum(np.exp(-((yy - c // w) ** 2 + (xx - c % w) ** 2) / (2.0 * r * r)) for c, r in zip(centres, radii))
    ref = np.clip(np.rint(rgb + 0.8 * 255.0 * np.minimum(spots, 1.0)[..., None]), 0, 255)
    assert np.abs(out.astype(int) - ref.astype(int)).max() <= 1
    a = corruptions.vignette(rgb, 0.5, None)
    gain = corruptions._vignette_gain(h, w, 0.5)
    assert not gain.flags.writeable and np.array_equal(a, corruptions.vignette(rgb, 0.5, None))
    np.testing.assert_array_equal(a[0, 0], np.rint(rgb[0, 0] * np.float32(0.5)))  # corners scaled by 1 - strength


def test_sensor_noise_has_the_documented_signal_dependent_std_and_gaussian_tails():
    from scipy.stats import norm

    std = 12.0
    for level in (40, 128, 215):
        rgb = np.full((256, 256, 3), level, np.uint8)
        d = corruptions.sensor_noise(rgb, std, np.random.default_rng(level)).astype(float) - level
        sd = std * np.sqrt(0.25 + 0.75 * level / 255)
        assert abs(d.mean()) < 0.05 * sd and d.std() == pytest.approx(sd, rel=0.02)
        k = np.floor(2 * sd)  # two-sided tail beyond ~2 sd of the rounded noise: |N(0, sd)| > k + 0.5
        assert np.mean(np.abs(d) > k) == pytest.approx(2 * norm.sf((k + 0.5) / sd), rel=0.06)
    z = corruptions.normal_table()
    assert not z.flags.writeable and np.all(np.diff(z) > 0) and z[0] == -z[-1]


def test_corruption_doctests():
    import doctest

    assert doctest.testmod(corruptions, raise_on_error=False).failed == 0
