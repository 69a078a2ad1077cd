"""A base for the scripted test policies of tests/sim: the :class:`sawam.protocols.Policy` members a test does not
script, so that each test policy is a real Policy (the episode runner refuses anything else)."""
import numpy as np

from sawam.batch import to_numpy
from sawam.protocols import PolicyMetadata


class ScriptedPolicy:
    """``needs_observation`` True; ``metadata`` from the class attributes (``cameras``, ``size`` ``(H, W)``,
    chunks of ``H`` actions of which ``n_exec`` are executed, ``with_depth``, ``test_time_crop``; 7-D
    ``delta_eef`` actions, proprio 9); ``select_action``: the first action of ``predict_chunk`` (``B,D``);
    ``reset`` does nothing. A subclass defines ``predict_chunk`` (``{"actions": B,H,D}``)."""

    needs_observation = True
    cameras = ("wrist", "agentview")
    size = (32, 32)
    H = 1
    n_exec = 1
    with_depth = True
    test_time_crop = None

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(cameras=tuple(self.cameras), image_size=tuple(self.size), action_dim=7, proprio_dim=9,
                              action_horizon=self.H, n_exec=self.n_exec, with_depth=self.with_depth,
                              action_space="delta_eef", uses_instruction=False, test_time_crop=self.test_time_crop)

    def reset(self, seed=None):
        pass

    def select_action(self, obs) -> np.ndarray:
        return to_numpy(self.predict_chunk(obs)["actions"])[:, 0]
