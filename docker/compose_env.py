"""The compose settings of a scenario, as shell assignments (used by docker/compose.sh).

    python docker/compose_env.py SCENARIO

prints DCUAV_SCENARIO, DCUAV_UAV1_ID.. (one per UAV of the scenario, at most the compose
file's four UAV services) and COMPOSE_PROFILES=multi when it has more than one UAV. Exit 2
with one line for an unknown scenario or too many UAVs.
"""

from __future__ import annotations

import shlex
import sys

UAV_SERVICES = 4  # uav1..uav4 in docker-compose.yml


def main(argv: list[str]) -> int:
    from dcuav.common.domain.scenario import Scenario

    if len(argv) != 1:
        print("usage: compose_env.py SCENARIO", file=sys.stderr)
        return 2
    try:
        scenario = Scenario.load(argv[0])
    except (ValueError, OSError) as exc:
        print(f"compose: {exc}", file=sys.stderr)
        return 2
    ids = list(scenario.uav_ids)
    if len(ids) > UAV_SERVICES:
        print(f"compose: {scenario.name} has {len(ids)} UAVs; the stack has {UAV_SERVICES} "
              "UAV services", file=sys.stderr)  # fmt: skip
        return 2
    out = {"DCUAV_SCENARIO": argv[0]}
    out |= {f"DCUAV_UAV{i}_ID": u for i, u in enumerate(ids, 1)}
    out["COMPOSE_PROFILES"] = "multi" if len(ids) > 1 else ""
    for key, value in out.items():
        print(f"{key}={shlex.quote(value)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
