"""The runtime dependencies of dcuav (pyproject.toml), split by who needs them.

    python3 docker/deps.py flight|recording [PYPROJECT]

``flight``: what the router, the GCU and the UAVs import (numpy, numba, zenoh, msgpack, ...);
``recording``: what only the logger, ``dcuav run`` and ``dcuav report`` add (rerun-sdk and
matplotlib). One requirement a line, as pyproject.toml writes it. The Dockerfile installs the
first into the flight image and the second on top of it for the full image. Standard library
only (it runs on the bare base image).
"""

from __future__ import annotations

import re
import sys
import tomllib

RECORDING = {"rerun-sdk", "matplotlib"}


def name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def split(pyproject: str) -> dict[str, list[str]]:
    with open(pyproject, "rb") as f:
        deps = tomllib.load(f)["project"]["dependencies"]
    unknown = RECORDING - {name(d) for d in deps}
    if unknown:
        raise SystemExit(f"deps.py: {sorted(unknown)} are no longer dependencies: update RECORDING")
    return {
        "flight": [d for d in deps if name(d) not in RECORDING],
        "recording": [d for d in deps if name(d) in RECORDING],
    }


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else ""
    if which not in ("flight", "recording"):
        raise SystemExit("usage: deps.py flight|recording [PYPROJECT]")
    print("\n".join(split(sys.argv[2] if len(sys.argv) > 2 else "pyproject.toml")[which]))
