"""Suite-wide set-up."""


def pytest_sessionstart(session) -> None:
    # Compile the numba kernels (or load them from the cache) once, here, before any test
    # starts GCU or UAV processes: otherwise, after a source change, several processes would
    # compile them at the same time, each for seconds, inside tests that wait with timeouts.
    # The kernels before the planner's import (which evaluates the model): a compilation is
    # then announced on stderr from its start, and runs in two processes.
    from dcuav.uav.planner_kernel import load_kernels

    load_kernels()
    from dcuav.uav.planner import compile_kernels

    compile_kernels()
