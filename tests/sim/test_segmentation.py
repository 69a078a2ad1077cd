"""Segmentation masks: robot / gripper / target labels agree with the depth and the simulator's geometry."""
import numpy as np
import pytest

from sawam.sim.env import MASK_LABELS, SimEnv, robot_mask, target_mask, union_mask
from sawam.sim.render import RenderError, backproject, validate_segmentation


def _target_centroid_errors(env, frame):
    k = env.intrinsics()
    pos = env.target_position()
    out = {}
    for cam in env.cameras:
        m = target_mask(frame.masks[cam])
        assert m.sum() >= 5, f"{cam}: the target covers only {m.sum()} pixels"
        pts = backproject(frame.depth[cam], k[cam], frame.extrinsics[cam])[m]
        out[cam] = float(np.linalg.norm(pts.mean(0) - pos))
    return out


def test_masks_on_lift_every_camera(lift_env):
    env = lift_env
    env.reset(seed=3)
    plain = env.observe()
    assert plain.masks == {}  # not rendered unless asked
    frame = env.observe(masks=True)
    for cam in env.cameras:  # the segmentation pass changes neither RGB nor depth
        np.testing.assert_array_equal(frame.rgb[cam], plain.rgb[cam])
        np.testing.assert_array_equal(frame.depth[cam], plain.depth[cam])
        lab = frame.masks[cam]
        assert lab.shape == (64, 64) and lab.dtype == np.uint8 and set(np.unique(lab)) <= set(MASK_LABELS.values())
        assert not (union_mask(lab) & (frame.depth[cam] == 0)).any()  # labelled pixels have a depth return
        np.testing.assert_array_equal(union_mask(lab), robot_mask(lab) | target_mask(lab))
    assert (frame.masks["wrist"] == MASK_LABELS["gripper"]).any()  # the fingers in the wrist view
    assert (frame.masks["side"] == MASK_LABELS["arm"]).any()
    errors = _target_centroid_errors(env, frame)
    assert max(errors.values()) < 0.03, errors
    # every cube pixel back-projects onto the cube (its box, 5 mm slack for edge pixels)
    cube = env.env.cube
    bid = env.env.sim.model.body_name2id(cube.root_body)
    centre, rot = env.target_position(), np.array(env.env.sim.data.body_xmat[bid]).reshape(3, 3)
    k = env.intrinsics()
    for cam in env.cameras:
        pts = backproject(frame.depth[cam], k[cam], frame.extrinsics[cam])[target_mask(frame.masks[cam])]
        local = np.abs((pts - centre) @ rot)
        assert np.mean((local <= np.array(cube.size) + 0.005).all(1)) > 0.95, cam
    # after the arm moves, the masks follow (the wrist camera moves with it)
    for _ in range(6):
        env.step(np.array([0.0, 0.3, 0.3, 0.0, 0.0, 0.0, -1.0]))
    moved = env.observe(masks=True)
    assert max(_target_centroid_errors(env, moved).values()) < 0.03


@pytest.mark.parametrize("task", ["Stack", "PickPlaceCan"])
def test_target_mask_backprojects_to_the_object(task):
    env = SimEnv(task, cameras=("wrist", "agentview", "side"), image_size=(64, 64))
    try:
        env.reset(seed=0)
        frame = env.observe(masks=True)
        errors = _target_centroid_errors(env, frame)
        assert max(errors.values()) < 0.03, errors
        assert env.target_body() == ("Can_main" if task == "PickPlaceCan" else env.env.cubeA.root_body)
    finally:
        env.close()


def test_segmentation_validation_and_perturbation(lift_env):
    from sawam.sim.perturb import Perturbation, parse_perturbations

    depth = np.ones((4, 4), np.float32)
    seg = np.zeros((4, 4), np.int32)
    validate_segmentation(seg, depth, 0, "ok")
    with pytest.raises(RenderError, match="outside the scene"):
        validate_segmentation(seg, depth, 3, "cam")
    seg[:2] = -1
    with pytest.raises(RenderError, match="disagree"):
        validate_segmentation(seg, depth, 0, "cam")
    lift_env.reset(seed=1)
    frame = lift_env.observe(masks=True)
    noisy = Perturbation(parse_perturbations("depth_holes=0.2"), 1).apply(frame)
    assert noisy.masks is frame.masks  # sensor noise leaves the labels alone
