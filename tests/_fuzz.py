"""What the fuzz tests share: the hypothesis settings of the two profiles, and the bounds every
generated input must end within.

    HYPOTHESIS_PROFILE=fast (default)  a few examples per property: part of `make test`
    HYPOTHESIS_PROFILE=long            many more: `make fuzz` (pytest -m fuzz)

The settings are applied per test (`@FUZZ`), not loaded globally, so another test module that
loads a profile of its own cannot change them.
"""

from __future__ import annotations

import contextlib
import os
import resource
import time

from hypothesis import HealthCheck, settings

from clvit.errors import ClvitError

PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "fast")
_EXAMPLES = {"fast": 50, "long": 1500}
# Each example gets its own bounds below; hypothesis' deadline would call a slow, loaded build
# machine "flaky".
FUZZ = settings(
    max_examples=_EXAMPLES.get(PROFILE, _EXAMPLES["fast"]),
    deadline=None,
    derandomize=PROFILE != "long",
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)
TIME_BOUND_S = 10.0
MEMORY_BOUND_BYTES = 1 << 30  # beyond what the process already maps


def _mapped_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


@contextlib.contextmanager
def memory_bound(extra_bytes: int = MEMORY_BOUND_BYTES):
    """Inside, the process may map at most `extra_bytes` more: an allocation beyond fails
    (MemoryError in numpy, or a crash in C code) instead of taking the machine's memory."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _mapped_bytes() + extra_bytes
    resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def result_or_clvit_error(read, *args, **kwargs):
    """read(...) within the time and memory bounds: its result, or None when it raised one
    ClvitError with a one-line message (any other exception fails the test)."""
    start = time.perf_counter()
    try:
        with memory_bound():
            return read(*args, **kwargs)
    except ClvitError as e:
        assert str(e) and "\n" not in str(e), repr(str(e))
        return None
    finally:
        assert time.perf_counter() - start < TIME_BOUND_S, f"took over {TIME_BOUND_S} s"
