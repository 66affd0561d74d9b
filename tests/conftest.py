"""Suite-wide set-up."""

from dcuav.uav.planner import compile_kernels


def pytest_sessionstart(session) -> None:
    # Compile the numba kernels (or load them from the cache) once, here, before any test
    # starts GCU or UAV processes: otherwise, after a source change, several processes would
    # compile them at the same time, each for ~10 s, inside tests that wait with timeouts.
    compile_kernels()
