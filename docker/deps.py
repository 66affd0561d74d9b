"""The runtime dependencies of dcuav (pyproject.toml), split by the image that needs them.

    python3 docker/deps.py flight|recording [PYPROJECT]

``flight``: what the router, the GCU and the UAVs import (numpy, numba, zenoh, msgpack, ...),
everything but rerun-sdk and matplotlib; ``recording``: what the logger (``dcuav record``),
``dcuav report`` and ``dcuav auth`` import, everything but numba (and so llvmlite: the logger
never runs the compiled kernels). One requirement a line, as pyproject.toml writes it. The
Dockerfile installs each into the virtual environment of its image (dcuav-flight, dcuav).
Standard library only (it runs on the bare base image).
"""

from __future__ import annotations

import re
import sys
import tomllib

RECORDING = {"rerun-sdk", "matplotlib"}  # only in the recording image
FLIGHT = {"numba"}  # only in the flight image


def name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def split(pyproject: str) -> dict[str, list[str]]:
    with open(pyproject, "rb") as f:
        deps = tomllib.load(f)["project"]["dependencies"]
    unknown = (RECORDING | FLIGHT) - {name(d) for d in deps}
    if unknown:
        raise SystemExit(
            f"deps.py: {sorted(unknown)} are no longer dependencies: update RECORDING, FLIGHT"
        )
    return {
        "flight": [d for d in deps if name(d) not in RECORDING],
        "recording": [d for d in deps if name(d) not in FLIGHT],
    }


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else ""
    if which not in ("flight", "recording"):
        raise SystemExit("usage: deps.py flight|recording [PYPROJECT]")
    print("\n".join(split(sys.argv[2] if len(sys.argv) > 2 else "pyproject.toml")[which]))
