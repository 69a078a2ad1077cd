"""docs/serving.md's client example runs as written against the shipped demo policy (served in-process on a
free port, the only change to the block: its URL), and its result has the policy's shapes."""
import re
from pathlib import Path

from sawam import SAWAMPolicy
from sawam.serve.server import ServerThread, create_app

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "serving.md"
SHIPPED = ROOT / "src" / "sawam" / "assets" / "demo_lift" / "sawam" / "policy"


def test_the_client_example_runs_against_the_shipped_policy():
    (code,) = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert "http://127.0.0.1:8777" in code and str(SHIPPED.relative_to(ROOT)) in DOC.read_text()
    policy = SAWAMPolicy.from_pretrained(SHIPPED)
    with ServerThread(create_app(policy)) as srv:
        scope: dict = {}
        exec(compile(code.replace("http://127.0.0.1:8777", srv.url), str(DOC), "exec"), scope)  # noqa: S102
    cfg = policy.cfg.policy
    assert scope["action"].shape == (cfg.action_dim,)
    assert scope["chunk"]["actions"].shape == (1, cfg.action_horizon, cfg.action_dim)
    assert set(scope["chunk"]["future_depth"]) == set(cfg.cameras) == set(scope["meta"].cameras)
