"""Perturbations change what the policy sees and nothing in the simulator."""
import numpy as np
import pytest

from sawam.sim.perturb import Perturbation, PerturbationSpec, parse_perturbations


def test_parse():
    spec = parse_perturbations("depth_holes=0.05, rgb_noise=0.02")
    assert spec.depth_holes == 0.05 and spec.rgb_noise == 0.02 and spec.active
    assert not parse_perturbations("").active
    with pytest.raises(ValueError, match="key=value"):
        parse_perturbations("depth_hole=0.1")
    with pytest.raises(ValueError, match="fraction"):
        PerturbationSpec(depth_holes=2.0)


@pytest.mark.parametrize("text", ["rgb_noise=0.05", "depth_noise=0.02", "depth_holes=0.1", "camera_pos=0.02",
                                  "camera_rot=3", "light=0.8"])
def test_perturbation_changes_observation_not_state(lift_env, text):
    env = lift_env
    env.reset(seed=4)
    model = env.model
    before = (env.get_state(), np.array(model.cam_pos), np.array(model.light_diffuse), np.array(env.data.qacc))
    clean = env.observe()
    p = Perturbation(parse_perturbations(text), seed=7)
    noisy = p.apply(env.observe(scene_hook=p.scene_hook if p.needs_scene_hook else None))
    after = (env.get_state(), np.array(model.cam_pos), np.array(model.light_diffuse), np.array(env.data.qacc))
    for b, a in zip(before, after):
        np.testing.assert_array_equal(b, a)
    changed = [c for c in clean.rgb if not (np.array_equal(clean.rgb[c], noisy.rgb[c])
                                            and np.array_equal(clean.depth[c], noisy.depth[c]))]
    assert changed == list(clean.rgb), f"{text}: unchanged cameras {set(clean.rgb) - set(changed)}"
    key = text.split("=")[0]
    if key in ("rgb_noise", "light"):  # RGB-only perturbations leave depth exact
        for c in clean.depth:
            np.testing.assert_array_equal(clean.depth[c], noisy.depth[c])
    if key.startswith("depth"):
        for c in clean.rgb:
            np.testing.assert_array_equal(clean.rgb[c], noisy.rgb[c])
    if key == "depth_holes":
        frac = np.mean([np.mean((noisy.depth[c] == 0) & (clean.depth[c] > 0)) for c in clean.depth])
        assert 0.05 < frac < 0.15
    if key.startswith("camera"):  # pose jitter moves RGB and depth together
        for c in clean.rgb:
            assert not np.array_equal(clean.depth[c], noisy.depth[c])
    # the clean render is unaffected by an earlier perturbed one
    again = env.observe()
    for c in clean.rgb:
        np.testing.assert_array_equal(clean.rgb[c], again.rgb[c])


def test_perturbation_is_seeded(lift_env):
    lift_env.reset(seed=1)
    frame = lift_env.observe()
    spec = parse_perturbations("rgb_noise=0.05,depth_holes=0.05")
    a, b = Perturbation(spec, 3).apply(frame), Perturbation(spec, 3).apply(frame)
    c = Perturbation(spec, 4).apply(frame)
    np.testing.assert_array_equal(a.depth["wrist"], b.depth["wrist"])
    assert not np.array_equal(a.rgb["wrist"], c.rgb["wrist"])
