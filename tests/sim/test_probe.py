"""The failure probe reads the policy's view from its metadata: image size, action horizon and test-time crop."""
from sawam.sim.experts import ExpertPolicy
from sawam.sim.probe import policy_view_info
from tests.sim.policies import ScriptedPolicy


class Viewer(ScriptedPolicy):
    H, n_exec, size = 6, 3, (48, 40)

    def predict_chunk(self, obs, **kw):
        raise AssertionError("not called")


def test_the_view_comes_from_the_metadata():
    for crop in (True, False):
        viewer = Viewer()
        viewer.test_time_crop = crop
        assert policy_view_info(viewer) == {"image_size": (48, 40), "crop": crop, "action_horizon": 6,
                                            "crop_assumed": False}
    # undeclared (a policy server of an older sawam): the training default, a crop, is assumed
    assert policy_view_info(Viewer()) == {"image_size": (48, 40), "crop": True, "action_horizon": 6,
                                          "crop_assumed": True}
    # a policy that observes nothing has no view (the static predictor's horizon then applies)
    assert policy_view_info(ExpertPolicy("Lift")) == {"image_size": None, "crop": False, "action_horizon": None,
                                                      "crop_assumed": False}
