"""What the serving tests share: one torch thread, and a micro SA-WAM policy built once per test module."""
import pytest
import torch

from sawam import SAWAMPolicy
from tests.helpers import codec_for, micro_config, synthetic_batch


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Intra-op threads spin-wait: on a shared 2-core runner one thread is several times faster."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def policy():
    """A random-weight micro policy (RGB-D, two cameras) with a codec fitted on synthetic depth."""
    cfg = micro_config()
    return SAWAMPolicy.build(cfg, codec=codec_for(cfg, synthetic_batch(cfg, batch=4, future=False)))

