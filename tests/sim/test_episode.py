"""The episode runner drives a policy through sawam.protocols: a SimulatorAware policy is attached to the runner's
env after every reset, a Closable one is closed with the runner, and one that observes nothing is never rendered
for."""
from sawam.protocols import Closable, Policy, SimulatorAware
from sawam.sim.episode import EpisodeRunner
from sawam.sim.evaluate import EvalConfig
from sawam.sim.experts import RandomPolicy


class Hooked(RandomPolicy):
    """The random policy, plus both optional hooks: it records the env it is attached to and its closing."""

    def __init__(self):
        super().__init__(seed=0)
        self.attached, self.closed = [], 0

    def attach(self, env):
        self.attached.append(env)

    def close(self):
        self.closed += 1


def test_hooks_are_called_by_protocol():
    policy = Hooked()
    assert isinstance(policy, Policy) and isinstance(policy, SimulatorAware) and isinstance(policy, Closable)
    runner = EpisodeRunner(EvalConfig("Lift", horizon=3, image_size=(32, 32), progress=False), "hooked", policy)
    try:
        recs = [runner.run(0, i) for i in range(2)]
    finally:
        runner.close()
    assert policy.attached == [runner.env, runner.env] and policy.closed == 1
    assert [r["length"] for r in recs] == [3, 3] and [r["renders"] for r in recs] == [0, 0]  # observes nothing

