"""The LIBERO harness modules of the package (sawam.sim.libero, sawam.sim.libero_eval) load in an environment
without torch, as the LIBERO environment is (its protocol loop is tested in test_libero_harness.py)."""
import subprocess
import sys

PROBE = """
import sys
sys.modules['torch'] = None  # the LIBERO environment has no torch
from sawam.protocols import Policy
from sawam.sim import libero, libero_eval
z = libero_eval.ZeroPolicy(cameras=('wrist',), image_size=(32, 48))
m = z.metadata
assert isinstance(z, Policy) and (m.cameras, m.image_size, m.n_exec, m.action_dim) == (('wrist',), (32, 48), 8, 7)
assert libero_eval.main.__module__ == 'sawam.sim.libero_eval' and libero.SUITE_MAX_STEPS['libero_10'] == 520
assert libero_eval.summarize({'runs': {}})['mean_over_seeds'] == 0.0
assert not [n for n in sys.modules if n.split('.')[0] == 'torch' and sys.modules[n] is not None]
print('ok')
"""


def test_harness_modules_load_without_torch():
    r = subprocess.run([sys.executable, "-c", PROBE], check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr
