"""The runtime's load-sensitive tests, run again beside CPU-bound processes.

Two tests once failed only when the machine was busy (issue 13): the recording of a real
`dcuav run` held 2 plan entries where 3 were sent (a starved logger missed a proposal; the
GCU's archive now fills such gaps), and a run stopped by a signal exited 0 (it had ended
first). Here they run in a child pytest while `BURNERS` processes spin on the 2 cores, so a
regression of either shows up in the suite and not only on a loaded CI machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BURNERS = 4  # twice the cores of the reference machine: the load the failures were seen at
CHILD_TIMEOUT_S = 900.0  # the child suite takes ~1-2 min at this load; a hang fails here
SELECTED = [
    "tests/test_recording.py::test_dcuav_run_recording",
    "tests/test_multiprocess.py::test_a_stopped_run_leaves_no_process_behind",
]
# Each burner spins until this long has passed, so none outlives the test even if this
# process is killed before its `finally`.
BURN_S = CHILD_TIMEOUT_S + 30.0


def _burner() -> subprocess.Popen:
    spin = f"import time\nend = time.monotonic() + {BURN_S}\nwhile time.monotonic() < end: pass"
    return subprocess.Popen([sys.executable, "-c", spin])


def _cpu_busy(pid: int) -> float:
    """CPU seconds used so far by `pid` (user + system), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.slow
def test_the_runtime_tests_pass_beside_cpu_load():
    burners = [_burner() for _ in range(BURNERS)]
    try:
        started = time.monotonic()
        child = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *SELECTED],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=CHILD_TIMEOUT_S,
        )
        wall = time.monotonic() - started
        # The load was real: the burners together kept at least half a core busy on average
        # (on 2 cores beside the child's processes they get about 1.3; 0.85 beside another
        # session's CPU-bound job: that machine was even busier).
        used = sum(_cpu_busy(b.pid) for b in burners)
        assert used > 0.5 * wall, f"the burners used {used:.0f} CPU s in {wall:.0f} s"
    finally:
        for b in burners:
            b.kill()
            b.wait(10)
    tail = "\n".join((child.stdout + child.stderr).splitlines()[-30:])
    assert child.returncode == 0, tail
    assert "4 passed" in child.stdout, tail
