"""sawam.serve.limits: defaults, validation messages naming the flag, MiB flags."""
import math
from dataclasses import fields, replace

import pytest

from sawam.serve.cli import LIMIT_HELP
from sawam.serve.limits import FLAGS, MIB, MIB_FIELDS, ServerLimits, from_flags


def test_every_limit_has_a_flag_and_help_and_valid_defaults():
    names = [f.name for f in fields(ServerLimits)]
    assert set(names) == set(FLAGS) == set(LIMIT_HELP) and set(MIB_FIELDS) <= set(names)
    d = ServerLimits().validate()
    assert (d.max_body_bytes, d.max_batch, d.max_num_steps, d.request_timeout_s) == (32 * MIB, 16, 32, 30.0)


def test_from_flags_converts_mib_and_names_the_bad_flag():
    lim = from_flags({"max_body_bytes": 0.5, "text_cache_bytes": 1, "max_sessions": 3, "header_timeout_s": 0.25})
    assert (lim.max_body_bytes, lim.text_cache_bytes, lim.max_sessions, lim.header_timeout_s) == (MIB // 2, MIB, 3, 0.25)
    for name, value, flag in [("max_body_bytes", math.nan, "--max-body-mb"), ("max_sessions", 0, "--max-sessions"),
                              ("max_batch", True, "--max-batch"), ("body_timeout_s", math.inf, "--body-timeout"),
                              ("idle_timeout_s", -1.0, "--idle-timeout"), ("max_num_steps", 2.0, "--max-num-steps")]:
        with pytest.raises(ValueError, match=flag):
            from_flags({name: value})
    assert replace(ServerLimits(), idle_timeout_s=0.0, session_min_idle_s=0.0).validate()  # 0: no keep-alive / plain LRU
