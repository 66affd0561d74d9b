"""A pytest plugin for the runs of `make mutation` only (`tools/mutation.py` loads it with
``-p mutation_plugin``; the suite never does).

- Identity: the tests must import `dcuav` from the scratch copy under test, never from the
  working tree (the editable install maps `dcuav` there). `DCUAV_MUTATION_ROOT` names the copy's
  `dcuav` folder; if any checked module comes from elsewhere, pytest stops with a usage error
  (exit 4), which mutmut and the driver both treat as fatal: a mutant must never count as
  killed, or survive, because the wrong code ran. `DCUAV_MUTATION_MUTATED=1` also demands
  mutmut's trampolines in the mutated modules (the code under test really is the mutated copy).
- Hypothesis: a profile for mutants. No example database (a failure found on one mutant must
  not be replayed on the next), derandomized (the same mutant gets the same examples, so a
  verdict is repeatable), no shrinking (a mutant that fails needs no minimal example), no
  deadline and no health checks (a slow mutant or a loaded machine must not fail a test). The
  example counts stay as each test sets them.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, settings

CHECKED = (
    "dcuav",
    "dcuav.gcu.world",
    "dcuav.gcu.broadphase",
    "dcuav.gcu.supervisor",
    "dcuav.common.net.wire",
    "dcuav.common.domain.messages",
)
MUTATED = CHECKED[1:]

settings.register_profile(
    "dcuav-mutation",
    database=None,
    derandomize=True,
    deadline=None,
    phases=(Phase.explicit, Phase.reuse, Phase.generate),
    suppress_health_check=list(HealthCheck),
    print_blob=False,
)
settings.load_profile("dcuav-mutation")


def pytest_configure(config: pytest.Config) -> None:
    root = os.environ.get("DCUAV_MUTATION_ROOT")
    if not root:
        raise pytest.UsageError("mutation_plugin: DCUAV_MUTATION_ROOT is not set")
    root_path = Path(root).resolve()
    for name in CHECKED:
        module = importlib.import_module(name)
        path = Path(module.__file__).resolve()
        if not path.is_relative_to(root_path):
            raise pytest.UsageError(
                f"mutation_plugin: {name} was imported from {path}, not from the copy under "
                f"test {root_path} (PYTHONPATH / sys.path order)"
            )
        mutated = os.environ.get("DCUAV_MUTATION_MUTATED") == "1" and name in MUTATED
        if mutated and "__mutmut_" not in path.read_text(encoding="utf-8"):
            raise pytest.UsageError(f"mutation_plugin: {path} holds no mutmut trampolines")


# Test files whose slow tests are whole runs (real processes, `dcuav run`, or whole scenes in
# this process): their fast tests judge the supervisor's inputs (physics, deviations,
# approvals, lost UAVs; observations, envelopes, the truth it must not hold) and run.
PROCESS_TEST_FILES = ("test_faults.py", "test_sensing.py", "test_rigid_body.py", "test_fleet.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list) -> None:
    """Deselect the slow tests of `PROCESS_TEST_FILES`: a mutant's verdict must come from
    this process's code, and a run of processes per mutant would not fit the budget."""
    keep, drop = [], []
    for item in items:
        slow = item.get_closest_marker("slow") is not None
        (drop if slow and item.path.name in PROCESS_TEST_FILES else keep).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
