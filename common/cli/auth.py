"""``dcuav auth SCENARIO --out DIR``: fresh credentials and the hub's access control for a run.

Writes, mode 0600, ``DIR/<role>.json`` (``{"user": ..., "password": ...}``) for ``gcu``,
``recorder`` and every UAV id of the scenario, ``DIR/users.txt`` (the dictionary the hub
checks them against) and ``DIR/acl.json5`` (what each role may publish and receive:
`dcuav.common.net.auth`). Give each service ``--auth DIR`` (or ``DCUAV_AUTH_DIR``), a directory
holding at least its own file; the hub (the GCU listening, or a router) also needs the
dictionary and the ACL. Passwords are random (``secrets``); running the command again replaces
them all.
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "auth",
        help="write fresh credentials for a scenario's roles and the hub's access control",
        description="Writes DIR/<role>.json for gcu, recorder and every UAV id, DIR/users.txt "
        "and DIR/acl.json5 for the hub (mode 0600); the services take --auth DIR.",
    )
    p.add_argument("scenario", help="shipped scenario name or TOML file")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where to write")
    p.add_argument(
        "--run",
        default=None,
        help="allow only this run id's keys (default: any run: the services' --run may vary)",
    )
    p.set_defaults(func=cmd_auth)


def cmd_auth(args: argparse.Namespace) -> int:
    from dcuav.common.net import auth, wire
    from dcuav.common.runtime.process import CliError, check_out_dir
    from dcuav.common.runtime.services import load_scenario

    scenario = load_scenario(args.scenario)
    if args.run is not None:
        try:
            wire.check_name("run", args.run)
        except wire.WireError as exc:
            raise CliError(f"--run: {exc}") from None
    with contextlib.suppress(OSError):  # check_out_dir names the problem
        args.out.mkdir(mode=0o700, parents=True, exist_ok=True)
    check_out_dir(args.out)
    try:
        written = auth.write(args.out, scenario.uav_ids, run=args.run)
    except (auth.AuthError, OSError) as exc:
        raise CliError(f"--out {args.out}: {exc}") from None
    roles = [r for r in written if r not in (auth.DICTIONARY, auth.ACL)]
    print(f"credentials of {', '.join(roles)}: {args.out}/<role>.json")
    print(f"for the hub: {written[auth.DICTIONARY]} {written[auth.ACL]}")
    return 0
