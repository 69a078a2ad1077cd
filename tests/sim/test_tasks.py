"""sawam.sim.tasks: the task table (no simulator needed): camera names, instructions and their paraphrases,
object-layout ranges, and the errors for unknown tasks and bad ranges."""
import pytest

from sawam.sim.tasks import DEFAULT_CAMERAS, TASKS, LayoutRange, task_spec


def test_camera_names_map_to_robosuite_cameras():
    lift, can = task_spec("Lift"), task_spec("PickPlaceCan")
    assert lift.camera_map() == {"wrist": "robot0_eye_in_hand", "agentview": "agentview", "side": "sideview"}
    assert can.camera_map(["side"]) == {"side": "frontview"}  # the PickPlace arena has no sideview
    assert lift.camera_map(["wrist", "top=birdview", "frontview"]) == {
        "wrist": "robot0_eye_in_hand", "top": "birdview", "frontview": "frontview"}  # renamed, raw
    given = {"a": "agentview"}
    assert lift.camera_map(given) == given and lift.camera_map(given) is not given
    with pytest.raises(ValueError, match="at least one camera"):
        lift.camera_map([])
    assert DEFAULT_CAMERAS["side"] == "sideview"


def test_unknown_tasks_are_named_with_the_known_ones():
    with pytest.raises(KeyError, match=r"unknown task 'Lfit' \(did you mean 'Lift'\?\); tasks: \['Lift', 'PickPl"):
        task_spec("Lfit")
    assert task_spec("Stack") is TASKS["Stack"]


def test_every_task_is_consistent():
    for key, spec in TASKS.items():
        assert spec.name == key and spec.env_name and spec.instruction and spec.horizon > 0, key
        assert spec.target, key  # the object the masks and the layout axis follow
        assert len(set(spec.paraphrases)) == len(spec.paraphrases) and spec.instruction not in spec.paraphrases, key
        if spec.layout is not None:
            assert all(0 < t < lim for t, lim in zip(spec.layout.train, spec.layout.limit)), key
    assert {k for k, s in TASKS.items() if s.side_camera == "frontview"} == {k for k in TASKS if "PickPlace" in k}


def test_layout_ranges_measure_the_distance_outside_the_training_box():
    lift = task_spec("Lift").layout
    assert (lift.train, lift.limit) == ((0.03, 0.03), (0.15, 0.15))
    assert lift.outside_distance((0.02, -0.03)) == 0.0  # inside (and on the edge)
    assert lift.outside_distance((0.05, 0.0)) == pytest.approx(0.02)
    assert lift.outside_distance((-0.04, 0.10)) == pytest.approx(0.07)  # Chebyshev: the larger excess
    stack = task_spec("Stack").layout
    assert stack.objects == ("cubeA", "cubeB") and stack.min_distance == 0.08


@pytest.mark.parametrize("kw, match", [
    ({"objects": ()}, "needs at least one object"),
    ({"train": (0.2, 0.03)}, r"need 0 < train < limit per axis, got train \(0.2, 0.03\), limit \(0.15, 0.15\)"),
    ({"train": (0.0, 0.03)}, "need 0 < train < limit"),
    ({"limit": (0.15,)}, "need 0 < train < limit"),
])
def test_bad_layout_ranges_are_refused(kw, match):
    args = {"objects": ("cube",), "reference": "table_offset", "train": (0.03, 0.03), "limit": (0.15, 0.15), **kw}
    with pytest.raises(ValueError, match=match):
        LayoutRange(**args)
