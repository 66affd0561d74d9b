"""docker-compose.yml, .env.example and the Dockerfile, tested without a Docker engine (issue 6).

The stack on a real engine (built, flown, killed, cut off) is tests/test_docker.py (issue 18);
this file needs no engine and checks what that one cannot cheaply:

- The stack as local processes (`test_compose_stack_as_local_processes`): docker-compose.yml is
  read, every active service's ``command`` (after the Dockerfile's ENTRYPOINT, ``dcuav`` being
  this environment's console script) runs as a local process with the service's
  ``environment`` on top of the Dockerfile's ENV, the router (``dcuav router``) too, on a free
  127.0.0.1 port: ``tcp/router:7447`` and ``tcp/[::]:7447`` are rewritten to it. Each service
  sees a folder of its own standing for its container's file system, holding only its bind
  mounts (``/runs``, and its credentials from `dcuav auth` under /run/secrets/dcuav), so a
  service that needed another's file would fail here. As with
  ``docker compose up --exit-code-from gcu`` (which implies ``--abort-on-container-exit``), the
  first service to exit stops the others with SIGTERM (SIGKILL after compose's default 10 s
  grace), and the stack's result is the GCU's exit code. Checked: exit code 0, summary.json
  ``ok``, and the recording, read back with `rerun.chunk.RrdReader`, matches the summary.
- The Dockerfile: it copies only paths that exist and that .dockerignore lets into the build
  context; those files alone build the project's wheel; it runs as a non-root user; its
  ENTRYPOINT and CMD run a ``dcuav`` subcommand that ``dcuav --help`` lists.
- The images' contents: the flight services import no Rerun, the logger, ``dcuav report``
  and ``dcuav auth`` no numba (the recording image has none); docker/strip.py strips a shared
  object and leaves every library loadable (those that patchelf edited included).
- Consistency: every service's command parses with dcuav's argparse and resolves to a valid
  bus configuration; the environment variables set are the ones the code reads; every
  ``${VARIABLE}`` is documented in .env.example with the same default; endpoints, image tag
  and mounts fit together.

Not covered here (tests/test_docker.py covers them on an engine): that the image builds,
Docker's DNS and bind-mount permissions, ``user:`` / ``init:`` / ``cap_drop`` (ignored by the
local run). Not covered anywhere here: the official ``eclipse/zenoh`` image
(docker/compose.zenohd.yml), which cannot be pulled on these machines.

docker-compose.yml is kept to a strict YAML subset that `read_strict_yaml` reads without
PyYAML: block mappings, scalars (double-quoted, ``true``/``false``, plain strings that YAML
could not read as anything else) and one-line lists written as JSON arrays of strings. Anything
else (anchors, block lists, tabs, duplicate keys, ...) is refused with the line number.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import queue
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import threading
import time
import tomllib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
ENV_EXAMPLE = ROOT / ".env.example"
ROUTER_IMAGE = "eclipse/zenoh"  # the official router image: docker/compose.zenohd.yml
IMAGE = "dcuav:0.1.0"  # the project's recording image (the logger's)
FLIGHT_IMAGE = "dcuav-flight:0.1.0"  # the project's flight image (router, GCU, UAVs)
ZENOHD_OVERRIDE = ROOT / "docker" / "compose.zenohd.yml"
STACK_TIMEOUT_S = 240.0  # a whole scenario on 2 busy cores; case2 takes ~2 s, crossing ~4 s
GRACE_S = 10.0  # compose's default stop_grace_period
POS_ATOL_M = 1e-4  # Rerun stores positions as float32 (60 m: ~4e-6 m rounding)

# The multi-UAV scene of .env.example (and of the README): crossing, four UAVs.
CROSSING_ENV = {
    "COMPOSE_PROFILES": "multi",
    "DCUAV_SCENARIO": "crossing",
    "DCUAV_UAV1_ID": "east",
    "DCUAV_UAV2_ID": "north",
    "DCUAV_UAV3_ID": "west",
    "DCUAV_UAV4_ID": "south",
}


# ---------------------------------------------------------------------------------------------
# A strict reader of the YAML subset docker-compose.yml is written in.
class ComposeFormatError(ValueError):
    """docker-compose.yml (or .env.example) steps outside the subset: names the line."""


_KEY_RE = re.compile(r"([A-Za-z0-9_.-]+):(?: (.*))?")
_INT_RE = re.compile(r"[-+]?[0-9]+")
_NUMBERISH_RE = re.compile(r"[-+]?(\.[0-9]|[0-9])[0-9_.eE+-]*|[-+]?\.(inf|Inf|INF|nan|NaN|NAN)")
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "null", "~"}  # YAML 1.1 or null, any case
_INDICATORS = set("-?:,[]{}#&*!|>'\"%@`")


def _strip_comment(line: str) -> str:
    """`line` without a ``#`` comment (one at the start, or after a space, outside quotes)."""
    quoted = escaped = False
    for i, ch in enumerate(line):
        if quoted:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                quoted = False
        elif ch == '"':
            quoted = True
        elif ch == "#" and (i == 0 or line[i - 1] == " "):
            return line[:i]
    return line


def _scalar(text: str, where: str):
    if text.startswith("["):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ComposeFormatError(f"{where}: a list must be a JSON array ({exc})") from None
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise ComposeFormatError(f"{where}: a list must hold strings only, got {text}")
        return value
    if text.startswith('"'):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ComposeFormatError(f"{where}: bad double-quoted string ({exc})") from None
        if not isinstance(value, str):
            raise ComposeFormatError(f"{where}: bad double-quoted string {text}")
        return value
    if text in ("true", "false"):
        return text == "true"
    if _INT_RE.fullmatch(text):
        return int(text)
    if (
        text[0] in _INDICATORS
        or ": " in text
        or text.endswith(":")
        or text.lower() in _YAML_WORDS
        or text.lower() in ("true", "false")
        or _NUMBERISH_RE.fullmatch(text)
        or "$" in text
    ):
        raise ComposeFormatError(f"{where}: plain scalar {text!r} is ambiguous: quote it")
    return text


def read_strict_yaml(text: str) -> dict:
    """The mapping in `text`, a document of the strict subset (see the module docstring)."""
    root: dict = {}
    stack: list[tuple[int, dict]] = [(0, root)]
    pending: tuple[int, dict, str] | None = None  # a key whose value is the block below it
    for lineno, raw in enumerate(text.splitlines(), 1):
        where = f"line {lineno}"
        if "\t" in raw:
            raise ComposeFormatError(f"{where}: a tab (indent with spaces)")
        line = _strip_comment(raw).rstrip()
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip(" "))
        body = line.strip()
        if pending is not None:
            parent_indent, parent, key = pending
            if indent <= parent_indent:
                raise ComposeFormatError(f"line {lineno - 1}: {key!r} has no value")
            parent[key] = {}
            stack.append((indent, parent[key]))
            pending = None
        while len(stack) > 1 and indent < stack[-1][0]:
            stack.pop()
        if indent != stack[-1][0]:
            raise ComposeFormatError(f"{where}: indentation {indent} matches no open block")
        if body.startswith(("- ", "---", "...")) or body == "-":
            raise ComposeFormatError(f"{where}: block lists and documents are not in the subset")
        match = _KEY_RE.fullmatch(body)
        if match is None:
            raise ComposeFormatError(f"{where}: expected 'key: value', got {body!r}")
        key, value = match.group(1), match.group(2)
        mapping = stack[-1][1]
        if key in mapping:
            raise ComposeFormatError(f"{where}: duplicate key {key!r}")
        if value is None or not value.strip():
            mapping[key] = None  # filled by the block below (or refused if there is none)
            pending = (indent, mapping, key)
        else:
            mapping[key] = _scalar(value.strip(), where)
    if pending is not None:
        raise ComposeFormatError(f"{pending[2]!r} at the end has no value")
    return root


# Interpolation, as compose does it: ${VAR}, ${VAR:-default}, ${VAR-default}, $$ for a $.
_VAR_RE = re.compile(r"\$(?:(\$)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?-)([^}$]*))?\})")


def interpolate(text: str, env: dict[str, str]) -> str:
    if "$" in _VAR_RE.sub("", text):
        raise ComposeFormatError(f"{text!r}: only ${{VAR}}, ${{VAR:-default}} and $$ are allowed")

    def one(m: re.Match) -> str:
        if m.group(1):
            return "$"
        name, op, default = m.group(2), m.group(3), m.group(4)
        if op is None:
            if name not in env:
                raise ComposeFormatError(f"${{{name}}} is unset and has no default")
            return env[name]
        return (env.get(name) or default) if op == ":-" else env.get(name, default)

    return _VAR_RE.sub(one, text)


def variables(node, found: dict[str, set] | None = None) -> dict[str, set[str | None]]:
    """Every ${VAR} in `node`, with the defaults it is given (None: no default)."""
    found = {} if found is None else found
    if isinstance(node, dict | list):
        for v in node.values() if isinstance(node, dict) else node:
            variables(v, found)
    elif isinstance(node, str):
        for m in _VAR_RE.finditer(node):
            if m.group(2):
                found.setdefault(m.group(2), set()).add(m.group(4))
    return found


def resolve(node, env: dict[str, str]):
    if isinstance(node, dict):
        return {k: resolve(v, env) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, env) for v in node]
    return interpolate(node, env) if isinstance(node, str) else node


def read_env_file(path: Path) -> tuple[dict[str, str], dict[str, str]]:
    """(assignments, commented-out assignments) of a .env file of ``KEY=VALUE`` lines."""
    assigned: dict[str, str] = {}
    commented: dict[str, str] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        target = assigned
        if line.startswith("#"):
            line, target = line.lstrip("#").strip(), commented
            if not re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", line):
                continue  # prose
        if not line:
            continue
        m = re.fullmatch(r"([A-Z_][A-Z0-9_]*)=([^\s'\"#]*)", line)
        if m is None:
            raise ComposeFormatError(f"{path.name} line {lineno}: expected KEY=VALUE: {raw!r}")
        if m.group(1) in assigned and target is assigned:
            raise ComposeFormatError(f"{path.name} line {lineno}: {m.group(1)} assigned twice")
        target[m.group(1)] = m.group(2)
    return assigned, commented


# ---------------------------------------------------------------------------------------------
# The Dockerfile.
@dataclass(frozen=True)
class Dockerfile:
    instructions: list[tuple[str, str]]  # (KEYWORD, arguments), continuation lines joined

    @classmethod
    def read(cls, path: Path = DOCKERFILE) -> Dockerfile:
        instructions, buf = [], ""
        for raw in path.read_text().splitlines():
            s = raw.strip()
            if s.startswith("#") or (not s and not buf):
                continue
            if s.endswith("\\"):
                buf += s[:-1].strip() + " "
                continue
            buf += s
            keyword, _, rest = buf.partition(" ")
            instructions.append((keyword.upper(), rest.strip()))
            buf = ""
        assert not buf, "the Dockerfile ends inside a continuation line"
        return cls(instructions)

    def all(self, keyword: str) -> list[str]:
        return [rest for k, rest in self.instructions if k == keyword]

    def exec_form(self, keyword: str) -> list[str]:
        """The last `keyword` (ENTRYPOINT, CMD) in exec form (a JSON array of strings)."""
        found = self.all(keyword)
        assert found, f"the Dockerfile has no {keyword}"
        value = json.loads(found[-1])
        assert isinstance(value, list) and all(isinstance(v, str) for v in value), found[-1]
        return value

    def env(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for rest in self.all("ENV"):
            for word in shlex.split(rest):
                key, sep, value = word.partition("=")
                assert sep, f"ENV {rest!r}: use the KEY=VALUE form"
                out[key] = value
        return out

    def copies(self) -> list[tuple[list[str], str]]:
        """(sources, destination) of every COPY from the build context."""
        out = []
        for rest in self.all("COPY") + self.all("ADD"):
            words = shlex.split(rest)
            if any(w.startswith("--from=") for w in words):
                continue
            words = [w for w in words if not w.startswith("--")]
            out.append((words[:-1], words[-1]))
        return out


# ---------------------------------------------------------------------------------------------
# The compose file, resolved for one environment.
def compose_file() -> dict:
    doc = read_strict_yaml(COMPOSE.read_text())
    assert set(doc) <= {"name", "services"}, f"top-level keys {sorted(doc)}"
    return doc


def default_env() -> dict[str, str]:
    """The settings of .env.example (what `cp .env.example .env` gives)."""
    return read_env_file(ENV_EXAMPLE)[0]


def active_services(env: dict[str, str]) -> dict[str, dict]:
    """The services `docker compose up` starts with `env` (profiles applied), interpolated."""
    profiles = {p for p in env.get("COMPOSE_PROFILES", "").split(",") if p}
    services = resolve(compose_file()["services"], env)
    return {
        name: svc
        for name, svc in services.items()
        if not svc.get("profiles") or profiles & set(svc["profiles"])
    }


def router_of(services: dict[str, dict]) -> tuple[str, int]:
    """The router service's name and the port it listens on (``tcp/[::]:PORT``, from
    ``DCUAV_ZENOH_LISTEN`` or ``--listen``)."""
    routers = [n for n, s in services.items() if (s.get("command") or [""])[0] == "router"]
    assert len(routers) == 1, f"one `dcuav router` service expected, got {routers}"
    args = services[routers[0]]["command"]
    listen = [args[i + 1] for i, a in enumerate(args) if a in ("--listen", "-l")]
    listen = listen or [services[routers[0]].get("environment", {}).get("DCUAV_ZENOH_LISTEN")]
    assert len(listen) == 1 and listen[0], f"router listens on {listen}"
    m = re.fullmatch(r"tcp/\[::\]:([0-9]+)", listen[0])
    assert m, f"router listen endpoint {listen[0]!r}: expected tcp/[::]:PORT"
    return routers[0], int(m.group(1))


def dcuav_services(services: dict[str, dict]) -> dict[str, dict]:
    """Every service of the project's images (the router included)."""
    return {n: s for n, s in services.items() if s.get("image") in (IMAGE, FLIGHT_IMAGE)}


def service_argv(svc: dict, dockerfile: Dockerfile) -> list[str]:
    """What the container runs: its entrypoint, then its command (or the image's CMD)."""
    entrypoint = svc.get("entrypoint") or dockerfile.exec_form("ENTRYPOINT")
    command = svc.get("command") or dockerfile.exec_form("CMD")
    return [*entrypoint, *command]


def bind_mounts(svc: dict) -> dict[str, str]:
    """container path -> host path of the service's bind mounts."""
    out = {}
    for spec in svc.get("volumes", []):
        host, container, *mode = spec.split(":")
        assert host.startswith(("./", "/")), f"{spec}: only bind mounts are expected"
        assert mode in ([], ["ro"], ["rw"]), spec
        out[container] = host
    return out


ENV_SETS = ("defaults", "crossing")


def env_set(name: str) -> dict[str, str]:
    """The compose settings of one tested configuration."""
    return {"defaults": default_env(), "crossing": {**default_env(), **CROSSING_ENV}}[name]


# ---------------------------------------------------------------------------------------------
# The strict reader itself.
@pytest.mark.parametrize(
    "text, message",
    [
        ("a:\n\tb: 1\n", "tab"),
        ("a: 1\na: 2\n", "duplicate key"),
        ("base: &x 1\n", "ambiguous"),
        ("a:\n  - b\n", "block lists"),
        ("a: yes\n", "ambiguous"),
        ("a: 1.0\n", "ambiguous"),
        ("a: x: y\n", "ambiguous"),
        ("a: [1, 2]\n", "strings only"),
        ("a: ['x']\n", "JSON array"),
        ("a:\nb: 1\n", "has no value"),
        ("a:\n    b: 1\n  c: 2\n", "indentation"),
    ],
)
def test_strict_reader_refuses_what_it_does_not_know(text, message):
    with pytest.raises(ComposeFormatError, match=message):
        read_strict_yaml(text)


def test_strict_reader_reads_the_subset():
    text = 'a:\n  b: ["x", "tcp/[::]:7447"]  # c\n  c: "q # not a comment"\n  d: true\nn: 7\n'
    assert read_strict_yaml(text) == {
        "a": {"b": ["x", "tcp/[::]:7447"], "c": "q # not a comment", "d": True},
        "n": 7,
    }
    env = {"A": "1", "E": ""}
    assert interpolate("${A}-${B:-2}-${E:-3}-${E-4}-$$", env) == "1-2-3--$"
    with pytest.raises(ComposeFormatError):
        interpolate("$A", env)


# ---------------------------------------------------------------------------------------------
# The Dockerfile.
def _dockerignore_allows(path: str) -> bool:
    """Whether the allow-list .dockerignore (``*`` then ``!name`` lines) keeps `path`."""
    lines = [ln.strip() for ln in DOCKERIGNORE.read_text().splitlines()]
    rules = [ln for ln in lines if ln and not ln.startswith("#")]
    assert rules[0] == "*", ".dockerignore is expected to be an allow-list starting with '*'"
    path = path.strip("/")
    allowed = [r[1:].strip("/") for r in rules if r.startswith("!")]
    return any(path == a or path.startswith(a + "/") for a in allowed)


def test_dockerfile_copies_only_what_exists():
    df = Dockerfile.read()
    # The base image is a build argument (a local one where no registry answers:
    # docs/compose.md), python:3.11-slim by default, for the build stage and the image alike.
    assert df.instructions[0] == ("ARG", "BASE_IMAGE=python:3.11-slim"), df.instructions[0]
    # Every stage starts from it or from an earlier stage; the images are the stages flight
    # and recording (the last: what a plain `docker build` makes).
    stages: list[str] = []
    for line in df.all("FROM"):
        parent, _, name = line.partition(" AS ")
        assert parent == "${BASE_IMAGE}" or parent in stages, f"FROM {line}"
        stages.append(name)
    assert stages[-1] == "recording" and "flight" in stages, stages
    copies = df.copies()
    sources = [s for srcs, _ in copies for s in srcs]
    for src in sources:
        assert not any(ch in src for ch in "*?["), f"COPY {src}: name files, not patterns"
        assert (ROOT / src).exists(), f"COPY {src}: no such file in the repository"
        assert _dockerignore_allows(src), f"COPY {src}: excluded from the build context"
    # `pip install .` needs what pyproject.toml names: its packages and its readme.
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = {"pyproject.toml", project["project"]["readme"]}
    setup = project["tool"]["setuptools"]
    assert setup["package-dir"] == {"dcuav": "."}, "dcuav is the repository's top level"
    # dcuav itself is the top-level __init__.py; dcuav.common.x is the folder common/x.
    needed |= {p.split(".")[1] if "." in p else "__init__.py" for p in setup["packages"]}
    copied = {s.strip("/").split("/")[0] for s in sources}
    assert needed <= copied, f"not copied: {sorted(needed - copied)}"
    assert not copied & {"tests", ".venv", ".git", "runs"}, copied


def test_dockerfile_installs_the_project_and_runs_as_a_user():
    df = Dockerfile.read()
    installs = [r for r in df.all("RUN") if re.search(r"\bpip wheel [^&]* \.(\s|$)", r)]
    assert installs, "no `pip wheel ... .` (the project from its own pyproject.toml)"
    deps = [r for r in df.all("RUN") if "deps.py flight /build/pyproject.toml" in r]
    assert deps, "the dependencies from pyproject.toml (docker/deps.py)"
    assert not any("[test]" in r or "-e " in r for r in df.all("RUN")), "test extra or editable"
    users = [(i, rest) for i, (k, rest) in enumerate(df.instructions) if k == "USER"]
    assert users and users[-1][1].split(":")[0] not in ("root", "0"), users
    last_run = max(i for i, (k, _) in enumerate(df.instructions) if k == "RUN")
    assert users[-1][0] > last_run, "USER must come after the last RUN"


def test_dockerfile_runs_a_dcuav_subcommand():
    from dcuav.common.cli import build_parser

    df = Dockerfile.read()
    assert df.exec_form("ENTRYPOINT") == ["dcuav"]
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "dcuav" in project["project"]["scripts"]
    cmd = df.exec_form("CMD")
    help_text = subprocess.run(
        [_console_script("dcuav"), "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    listed = set(re.findall(r"^\s{4}(\S+)\s", help_text, flags=re.M))
    assert cmd[0] in listed, f"CMD {cmd}: `dcuav --help` lists {sorted(listed)}"
    build_parser().parse_args(cmd)


def test_dockerfile_sources_build_the_package(tmp_path):
    """The files the Dockerfile copies, and only those, laid out as in the image, make a
    complete source distribution: packages, scenarios, readme and the console script. (Offline
    and with this environment's setuptools, through its PEP 517 hook; `pip install .` in the
    image builds the wheel from the same files.)"""
    df = Dockerfile.read()
    workdir = [w for k, w in df.instructions[: _first_copy(df)] if k == "WORKDIR"]
    assert workdir, "a WORKDIR before the first COPY"
    context = tmp_path / "image" / workdir[-1].lstrip("/")
    context.mkdir(parents=True)
    for sources, dest in df.copies():
        if dest.startswith("/"):
            continue  # not the sources (the wheelhouse, a script of the build stage)
        target = context / dest
        for src in sources:
            path = ROOT / src
            if path.is_dir():
                ignore = shutil.ignore_patterns("__pycache__")
                shutil.copytree(path, target, dirs_exist_ok=True, ignore=ignore)
            else:
                target.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, target / path.name)
    dist = tmp_path / "dist"
    hook = f"from setuptools import build_meta; print(build_meta.build_sdist({str(dist)!r}))"
    proc = subprocess.run(
        [sys.executable, "-c", hook], cwd=context, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (sdist,) = dist.glob("dcuav-*.tar.gz")
    with tarfile.open(sdist) as tf:
        names = {n.split("/", 1)[1] for n in tf.getnames() if "/" in n}
        entry_points = tf.extractfile(
            tf.getmember(f"{sdist.name[:-7]}/dcuav.egg-info/entry_points.txt")
        )
        assert "dcuav = dcuav.common.cli:main" in entry_points.read().decode()
    wanted = {project["project"]["readme"], "__init__.py", "common/cli/__init__.py", "gcu/node.py"}
    wanted |= {"uav/node.py"}
    wanted |= {f"scenarios/{p.name}" for p in (ROOT / "scenarios").glob("*.toml")}
    assert wanted <= names, f"missing from the package: {sorted(wanted - names)}"


def test_the_flight_image_has_what_the_flight_imports():
    """The flight image (router, GCU, UAVs) lacks rerun-sdk and matplotlib
    (docker/deps.py): the modules of those services, and their commands' start, import
    neither (nor pyarrow or PIL, which come with them)."""
    sys.path.insert(0, str(ROOT / "docker"))
    try:
        import deps
    finally:
        sys.path.pop(0)
    split = deps.split(str(ROOT / "pyproject.toml"))
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert set(split["flight"]) | set(split["recording"]) == set(project["project"]["dependencies"])
    code = (
        "import sys\n"
        "import dcuav.gcu.node, dcuav.uav.node, dcuav.common.runtime.services\n"
        "import dcuav.common.runtime.router, dcuav.uav.planner_kernel\n"
        "from dcuav.common.cli import build_parser\n"
        "for c in ('gcu', 'uav', 'router', 'health', 'auth'):\n"
        "    build_parser([__import__('dcuav.common.cli', fromlist=['COMMANDS']).COMMANDS[c]])\n"
        "bad = {'rerun', 'matplotlib', 'pyarrow', 'PIL'} & {m.split('.')[0] for m in sys.modules}\n"
        "print(sorted(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"the flight services import {out.stdout}"


@pytest.mark.skipif(shutil.which("strip") is None, reason="no strip (binutils) on PATH")
def test_strip_keeps_what_the_loader_maps(tmp_path):
    """docker/strip.py (the images' build stages): a shared object loses its symbols and still
    works; one that patchelf edited (auditwheel's grafted libraries, numpy.libs/) is either
    stripped with its segments intact or left as it was: every file still loads."""
    import msgpack
    import numpy

    site = tmp_path / "site"
    (site / "msgpack").mkdir(parents=True)
    (ext,) = Path(msgpack.__file__).parent.glob("_cmsgpack*.so")
    shutil.copy2(ext, site / "msgpack" / ext.name)
    libs = Path(numpy.__file__).parent.parent / "numpy.libs"
    shutil.copytree(libs, site / "numpy.libs")
    out = subprocess.run(
        [sys.executable, str(ROOT / "docker" / "strip.py"), str(site)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    stripped = site / "msgpack" / ext.name
    assert stripped.stat().st_size < ext.stat().st_size, out.stdout
    code = (
        "import ctypes, importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('msgpack._cmsgpack', {str(stripped)!r})\n"
        "mod = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(mod)\n"
        "assert mod.unpackb(mod.Packer().pack({'a': [1, 2.5]})) == {'a': [1, 2.5]}\n"
        "for path in sys.argv[1:]:\n"
        "    ctypes.CDLL(path)\n"
        "print('ok')\n"
    )
    loads = subprocess.run(
        [sys.executable, "-c", code, *map(str, sorted((site / "numpy.libs").iterdir()))],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert loads.stdout.strip() == "ok", loads.stdout + loads.stderr + out.stdout


def test_the_recording_image_has_what_the_logger_imports(tmp_path):
    """The recording image (the logger, `dcuav report`, `dcuav auth`) lacks numba and llvmlite
    (docker/deps.py): with both made unimportable, the logger's modules import, those
    commands' parsers build, and `dcuav report` draws a finished run's figures."""
    sys.path.insert(0, str(ROOT / "docker"))
    try:
        import deps
    finally:
        sys.path.pop(0)
    split = deps.split(str(ROOT / "pyproject.toml"))
    assert not any(deps.name(d) in ("numba", "llvmlite") for d in split["recording"])
    (tmp_path / "sitecustomize.py").write_text(
        "import sys\n"
        "class _NoKernels:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('numba', 'llvmlite'):\n"
        "            raise ImportError(f'not in the recording image: {name}')\n"
        "sys.meta_path.insert(0, _NoKernels())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    code = (
        "import sys\n"
        "import dcuav.common.runtime.logger, dcuav.common.recording.recorder\n"
        "import dcuav.common.recording.report, dcuav.common.net.bus, dcuav.common.net.auth\n"
        "from dcuav.common.cli import build_parser, COMMANDS\n"
        "for c in ('record', 'report', 'auth', 'health'):\n"
        "    build_parser([COMMANDS[c]])\n"
        "print(sorted({'numba', 'llvmlite'} & {m.split('.')[0] for m in sys.modules}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"the logger imports {out.stdout}"
    # A run's folder (flown.csv, summary.json, run.json), from the in-process run (numba
    # allowed), then its report drawn without numba.
    run = tmp_path / "run"
    subprocess.run(
        [_console_script("dcuav"), "run", "case2", "--in-process", "--no-record", "--out",
         str(run)], capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    report = subprocess.run(
        [_console_script("dcuav"), "report", str(run), "--quiet"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert report.returncode == 0, report.stdout + report.stderr
    assert sorted((run / "report").glob("*.png")), "no figures"


def _first_copy(df: Dockerfile) -> int:
    """The first COPY of the sources (into the WORKDIR: a relative destination)."""
    return next(
        i
        for i, (k, rest) in enumerate(df.instructions)
        if k == "COPY" and not shlex.split(rest)[-1].startswith("/")
    )


def _console_script(name: str) -> str:
    """The console script `name` of the environment running the tests (the image's PATH)."""
    found = shutil.which(name, path=str(Path(sys.executable).parent))
    assert found, f"no {name} console script next to {sys.executable} (pip install -e .)"
    return found


# ---------------------------------------------------------------------------------------------
# Consistency of the compose file.
def test_compose_routes_through_dcuav_router_and_pins_the_official_image():
    """The router is `dcuav router` from the project's flight image (built by this service;
    the logger's service builds the recording image), enforcing the credentials; the official
    image, the documented alternative (docker/compose.zenohd.yml), is pinned at the Python
    library's version."""
    services = compose_file()["services"]
    name, port = router_of(services)
    router = services[name]
    assert router["image"] == FLIGHT_IMAGE and router["build"]["context"] == "."
    assert router["build"]["target"] == "flight"
    builds = {n: s["build"] for n, s in services.items() if "build" in s}
    assert sorted(builds) == sorted([name, "logger"]), builds
    assert "target" not in builds["logger"] and services["logger"]["image"] == IMAGE
    for build in builds.values():
        assert build["args"] == {"BASE_IMAGE": "${DCUAV_BASE_IMAGE:-python:3.11-slim}",
                                 "PIP_INSTALL_ARGS": "${DCUAV_PIP_INSTALL_ARGS:-}"}  # fmt: skip
    others = {s["image"] for n, s in services.items() if n != "logger"}
    assert others == {FLIGHT_IMAGE}, "the router, the GCU and the UAVs in the flight image"
    assert "--auth" in router["command"] and "--insecure" not in router["command"]
    assert router.get("init") is True and port == 7447
    version = importlib.metadata.version("eclipse-zenoh")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert f"eclipse-zenoh=={version}" in project["project"]["dependencies"]
    official = read_strict_yaml(ZENOHD_OVERRIDE.read_text())["services"][name]
    assert official["image"] == f"{ROUTER_IMAGE}:{version}"
    assert official["build"]["args"] == {"ZENOH_VERSION": version}
    zenohd = (ROOT / official["build"]["context"] / "Dockerfile").read_text()
    assert "FROM eclipse/zenoh:${ZENOH_VERSION}" in zenohd
    assert "--no-multicast-scouting" in official["command"]
    assert official.get("init") is True, "zenohd as PID 1 would ignore SIGTERM"
    assert "tcp/[::]:7447" in official["command"]


def test_compose_services_run_unprivileged_with_their_own_credentials():
    """Every container runs as the host user without capabilities; each mounts, read-only,
    only its own role's file of `dcuav auth` (the router: the dictionary and the ACL)."""
    from dcuav.common.domain.scenario import Scenario

    env = env_set("crossing")
    services = active_services(env)
    scenario = Scenario.load(env["DCUAV_SCENARIO"])
    for name, svc in services.items():
        assert svc["user"] == "1000:1000" and svc["cap_drop"] == ["ALL"], name
        assert svc["security_opt"] == ["no-new-privileges:true"], name
        args = svc["command"]
        role = {"gcu": "gcu", "record": "recorder", "router": None}.get(args[0])
        if args[0] == "uav":
            role = args[args.index("--id") + 1]
        wanted = ["users.txt", "acl.json5"] if role is None else [f"{role}.json"]
        secrets_dir = f"./secrets/{scenario.name}"
        expected = {f"/run/secrets/dcuav/{f}": f"{secrets_dir}/{f}" for f in wanted}
        mounts = {c: h for c, h in bind_mounts(svc).items() if c.startswith("/run/secrets/")}
        assert mounts == expected, (name, mounts)
        assert all(v.endswith(":ro") for v in svc["volumes"] if "/run/secrets/" in v), name
        assert args[args.index("--auth") + 1] == "/run/secrets/dcuav", name
    assert sorted(a["command"][3] for a in services.values() if a["command"][0] == "uav") == sorted(
        scenario.uav_ids
    )


def container_root(svc: dict, host_dir: Path, root: Path) -> Path:
    """`root`, made to stand for the service's container file system: a symbolic link per
    bind mount (its host path resolved against `host_dir`), nothing else."""
    for container, host in bind_mounts(svc).items():
        link = root / container.lstrip("/")
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to((host_dir / host).resolve())
    return root


def localize(svc: dict, text: str, root: Path, endpoint: str | None = None) -> str:
    """`text` (an argument or environment value) as seen from `root`: a path in or above a
    bind mount moved under `root`; the router's endpoints replaced by `endpoint`."""
    if endpoint is not None:
        for name in ("router", "[::]"):
            text = text.replace(f"tcp/{name}:7447", endpoint)
    for container in bind_mounts(svc):
        if (
            text == container
            or text.startswith(container + "/")
            or container.startswith(text + "/")
        ):
            return str(root) + text
    return text


def _fresh_env(monkeypatch, svc: dict, root: Path) -> None:
    for key in [k for k in os.environ if k.startswith("DCUAV_")]:
        monkeypatch.delenv(key)
    for key, value in svc.get("environment", {}).items():
        monkeypatch.setenv(key, localize(svc, str(value), root))


@pytest.mark.parametrize("env_name", ENV_SETS)
def test_compose_commands_parse_and_fit_together(env_name, monkeypatch, tmp_path):
    """Every service's command parses with dcuav's argparse and resolves (flags, then its
    environment, with only its own mounts) to a client of the router with its role's
    credentials, or to the router enforcing the run's access control; the UAV services fly
    each UAV of the scenario once; the GCU and the logger write into the same bind-mounted
    folder."""
    from dcuav.common.cli import build_parser
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.net import auth
    from dcuav.common.runtime.router import router_config
    from dcuav.common.runtime.services import bus_config

    env = env_set(env_name)
    services = active_services(env)
    router, port = router_of(services)
    scenario = Scenario.load(env["DCUAV_SCENARIO"])
    auth.write(tmp_path / "secrets" / scenario.name, scenario.uav_ids)
    (tmp_path / "runs").mkdir()
    df = Dockerfile.read()
    by_command: dict[str, list[tuple[str, object]]] = defaultdict(list)
    for name, svc in dcuav_services(services).items():
        if name != router:
            assert router in svc.get("depends_on", []), f"{name}: depends on {router}"
        root = container_root(svc, tmp_path, tmp_path / "roots" / name)
        argv = [localize(svc, a, root) for a in service_argv(svc, df)]
        assert argv[0] == "dcuav", f"{name}: {argv}"
        try:
            args = build_parser().parse_args(argv[1:])
        except SystemExit as exc:
            pytest.fail(f"{name}: `{shlex.join(argv)}` does not parse (exit {exc.code})")
        _fresh_env(monkeypatch, svc, root)
        if args.command == "router":
            cfg = router_config(args)
            assert cfg["mode"] == "router" and cfg["listen"]["endpoints"] == [f"tcp/[::]:{port}"]
            assert cfg["access_control"]["enabled"] and cfg["scouting"]["multicast"] == {
                "enabled": False
            }
            continue
        bus = bus_config(args, default_mode="peer" if args.command == "gcu" else "client")
        assert bus.mode == "client" and bus.connect == (f"tcp/{router}:{port}",), (name, bus)
        assert bus.auth is not None and bus.auth.dictionary_file is None, name  # a client
        by_command[args.command].append((name, args))
    assert sorted(by_command) == ["gcu", "record", "uav"], sorted(by_command)
    (gcu_name, gcu), (logger_name, logger) = by_command["gcu"][0], by_command["record"][0]
    assert {a.scenario for cmd in by_command.values() for _, a in cmd} == {scenario.name}
    flown = sorted(a.uav_id for _, a in by_command["uav"])
    assert flown == sorted(scenario.uav_ids), f"UAV services fly {flown}"
    assert gcu.expect_recorder, "the GCU must not start the clock before the logger listens"
    # The same host folder, through each container's own mount.
    assert logger.out.parent.resolve() == gcu.out.resolve(), "the recording beside summary.json"
    for name, path in ((gcu_name, gcu.out), (logger_name, logger.out)):
        mounts = bind_mounts(services[name])
        root = tmp_path / "roots" / name
        assert any(path.is_relative_to(str(root) + c) for c in mounts), f"{name}: {path}"


def test_compose_environment_is_read_by_the_code():
    import dcuav.common.net.bus
    import dcuav.common.runtime.services

    read = {
        value
        for module in (dcuav.common.net.bus, dcuav.common.runtime.services)
        for key, value in vars(module).items()
        if key.startswith("ENV_") and isinstance(value, str)
    }
    for name, svc in compose_file()["services"].items():
        unknown = set(svc.get("environment") or {}) - read
        assert not unknown, f"{name} sets {sorted(unknown)}; the code reads {sorted(read)}"


def test_compose_variables_are_documented_with_their_defaults():
    used = variables(compose_file())
    assigned, commented = read_env_file(ENV_EXAMPLE)
    documented = set(assigned) | set(commented)
    assert set(used) <= documented, f"undocumented: {sorted(set(used) - documented)}"
    assert documented - set(used) <= {"COMPOSE_PROFILES"}, sorted(documented - set(used))
    for name, defaults in used.items():
        assert len(defaults) == 1, f"{name} has several defaults in compose: {defaults}"
    for name, value in assigned.items():
        assert used[name] == {value}, f".env.example {name}={value}, compose {used[name]}"
    assert set(CROSSING_ENV.items()) <= set(commented.items()), "the crossing example"


# ---------------------------------------------------------------------------------------------
# The stack as local processes.
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class StackRun:
    codes: dict[str, int]  # every service's exit code (negative: killed by that signal)
    first: str  # the service whose exit stopped the stack
    killed: list[str]  # services that needed SIGKILL after the grace period
    logs: dict[str, Path]
    runs: Path  # the host folder of the ./runs bind mount

    def log_tails(self, lines: int = 30) -> str:
        parts = []
        for name, path in self.logs.items():
            tail = path.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {name} (exit {self.codes.get(name)}) ---\n" + "\n".join(tail))
        return "\n".join(parts)


ROUTER_TRIES = 3  # the free port may be taken between _free_port() and the router's bind


def run_stack(env: dict[str, str], tmp_path: Path) -> StackRun:
    """`docker compose up --exit-code-from gcu` with `env`, as local processes (the router
    first, as compose starts it first). A router that could not open its endpoint (exit 3, a
    port taken since `_free_port` chose it) is given a new port, at most ROUTER_TRIES times."""
    from dcuav.common.runtime.process import EXIT_FAILED

    for attempt in range(ROUTER_TRIES):  # bounded
        base = tmp_path / f"try{attempt}" if attempt else tmp_path
        base.mkdir(exist_ok=True)
        run = _run_stack_once(env, base)
        router = router_of(active_services(env))[0]
        if not (run.first == router and run.codes[router] == EXIT_FAILED):
            return run
    return run


def _run_stack_once(env: dict[str, str], tmp_path: Path) -> StackRun:
    from dcuav.common.domain.scenario import Scenario
    from dcuav.common.net import auth

    services = active_services(env)
    router_name, port = router_of(services)
    scenario = Scenario.load(env["DCUAV_SCENARIO"])
    auth.write(tmp_path / "secrets" / scenario.name, scenario.uav_ids)
    df = Dockerfile.read()
    runs = tmp_path / "runs"
    runs.mkdir()
    logs_dir = tmp_path / "logs"
    logs_dir.mkdir()
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    # NUMBA_CACHE_DIR names a directory of the image; here the kernels' in-tree cache (made
    # ready by conftest.py) serves instead. PATH is the image's: this environment's instead.
    skip = ("NUMBA_CACHE_DIR", "PATH")
    base_env.update({k: v for k, v in df.env().items() if k not in skip})
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    exits: queue.Queue = queue.Queue()
    codes: dict[str, int] = {}
    killed: list[str] = []
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    ordered = sorted(dcuav_services(services).items(), key=lambda kv: kv[0] != router_name)

    try:
        for name, svc in ordered:
            root = container_root(svc, tmp_path, tmp_path / "roots" / name)
            argv = [localize(svc, a, root, endpoint) for a in service_argv(svc, df)]
            argv[0] = _console_script(argv[0])
            proc_env = dict(base_env)
            environment = svc.get("environment", {}).items()
            proc_env.update({k: localize(svc, str(v), root, endpoint) for k, v in environment})
            logs[name] = logs_dir / f"{name}.log"
            with logs[name].open("w") as log:
                procs[name] = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=proc_env,
                    cwd=tmp_path,
                    start_new_session=True,
                )
            threading.Thread(
                target=lambda n=name, p=procs[name]: exits.put((n, p.wait())), daemon=True
            ).start()
        try:
            first, codes[first] = exits.get(timeout=STACK_TIMEOUT_S)
        except queue.Empty:
            raise AssertionError(f"no service ended within {STACK_TIMEOUT_S:g} s") from None
        # --abort-on-container-exit: the first exit stops every other container, the router too.
        for name, proc in procs.items():
            if name not in codes:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + GRACE_S
        while len(codes) < len(procs):
            try:
                name, code = exits.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            codes[name] = code
    finally:
        for name, proc in procs.items():
            if proc.poll() is None:
                killed.append(name)
                proc.kill()
        for name, proc in procs.items():
            codes.setdefault(name, proc.wait(timeout=GRACE_S))
    return StackRun(codes, first, killed, logs, runs)


def recorded_flown(path: Path) -> tuple[dict[str, list[list[float]]], list[str]]:
    """From a recording: each UAV's flown points ``[sim_time_s, x, y, z]`` and the event texts."""
    from rerun.chunk import RrdReader

    from dcuav.common.recording.recorder import SIM_TIME

    flown: dict[str, list[list[float]]] = defaultdict(list)
    texts: list[str] = []
    for chunk in RrdReader(path).store().stream():
        parts = chunk.entity_path.strip("/").split("/")
        batch = chunk.to_record_batch()
        if parts[:2] == ["world", "uavs"] and parts[3:] == ["flown"]:
            if "Points3D:positions" not in batch.schema.names:
                continue
            for row in batch.select([SIM_TIME, "Points3D:positions"]).to_pylist():
                flown[parts[2]].append(
                    [row[SIM_TIME].total_seconds(), *row["Points3D:positions"][0]]
                )
        elif parts == ["events"]:
            texts += [t for row in batch.select(["TextLog:text"]).to_pylist()
                      for t in row["TextLog:text"]]  # fmt: skip
    return {uav: sorted(points) for uav, points in flown.items()}, texts


@pytest.mark.slow
@pytest.mark.parametrize("env_name", ENV_SETS)
def test_compose_stack_as_local_processes(env_name, tmp_path):
    from dcuav.common.domain.scenario import Scenario

    env = env_set(env_name)
    scenario = Scenario.load(env["DCUAV_SCENARIO"])
    result = run_stack(env, tmp_path)
    report = f"first to exit: {result.first}, codes {result.codes}\n{result.log_tails()}"
    assert result.codes["gcu"] == 0, report  # the stack's exit code (--exit-code-from gcu)
    assert not result.killed, report  # every service honours SIGTERM within the grace period
    # The others' codes are not the stack's; each ended by itself (0) or by the SIGTERM while
    # running (130). A SIGTERM after a service's run ended is ignored (`stop_on_signals`), so
    # no service dies of it (-15) and compose never reports 143 for a finished run.
    assert set(result.codes.values()) <= {0, 130}, report
    out = result.runs / env["DCUAV_SCENARIO"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is True and summary["scenario"] == scenario.name, summary
    assert sorted(summary["uavs"]) == sorted(scenario.uav_ids)
    flown, texts = recorded_flown(out / "recording.rrd")
    assert sorted(flown) == sorted(scenario.uav_ids), report
    for uav, u in summary["uavs"].items():
        np.testing.assert_allclose(flown[uav], u["flown"], atol=POS_ATOL_M, err_msg=uav)
    assert any(t.startswith("run ended") for t in texts), "the logger recorded the end of the run"


# ---------------------------------------------------------------------------------------------
# The image's health check (`dcuav health`), on a made-up /proc.
_TCP_HEADER = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid\n"


def _fake_proc(tmp_path: Path, argv: list[str], env: dict[str, str], tcp: list[str]) -> Path:
    proc = tmp_path / "proc"
    (proc / "7").mkdir(parents=True)
    (proc / "7" / "cmdline").write_bytes(b"\0".join(a.encode() for a in argv) + b"\0")
    (proc / "7" / "environ").write_bytes(b"\0".join(f"{k}={v}".encode() for k, v in env.items()))
    (proc / "1").mkdir()
    (proc / "1" / "cmdline").write_bytes(b"/sbin/docker-init\0--\0")
    (proc / "net").mkdir()
    lines = [f"   {i}: {line} 00000000:00000000 00:00000000 00000000  1000\n" for i, line in
             enumerate(tcp)]  # fmt: skip
    (proc / "net" / "tcp").write_text(_TCP_HEADER + "".join(lines))
    (proc / "net" / "tcp6").write_text(_TCP_HEADER)
    return proc


@pytest.mark.parametrize(
    "argv, env, tcp, healthy",
    [
        # The router: listening on 7447 (0x1D17), from DCUAV_ZENOH_LISTEN or --listen.
        (["/opt/dcuav/bin/dcuav", "router"], {"DCUAV_ZENOH_LISTEN": "tcp/[::]:7447"},
         ["00000000:1D17 00000000:0000 0A"], True),
        (["/opt/dcuav/bin/dcuav", "router", "--listen", "tcp/[::]:7448"], {},
         ["00000000:1D17 00000000:0000 0A"], False),
        # A client: an established connection to the router's port, or not.
        (["/usr/bin/python3", "/opt/dcuav/bin/dcuav", "uav", "case2", "--id", "uav1"],
         {"DCUAV_ZENOH_CONNECT": "tcp/router:7447"}, ["020012AC:A0B4 030012AC:1D17 01"], True),
        (["/opt/dcuav/bin/dcuav", "gcu", "case2"], {"DCUAV_ZENOH_CONNECT": "tls/router:7447"},
         ["020012AC:A0B4 030012AC:1D17 02"], False),  # SYN_SENT: still connecting
        (["/opt/dcuav/bin/dcuav", "auth", "case2"], {}, [], False),  # not a service
    ],
)  # fmt: skip
def test_health_check_reads_proc(tmp_path, argv, env, tcp, healthy):
    from dcuav.common.runtime.router import health

    ok, why = health(_fake_proc(tmp_path, argv, env, tcp))
    assert ok is healthy, why


def test_dcuav_router_refuses_to_listen_on_tcp_without_credentials(tmp_path, monkeypatch):
    from dcuav.common.cli import build_parser
    from dcuav.common.net import auth
    from dcuav.common.runtime.process import CliError
    from dcuav.common.runtime.router import router_config

    for key in [k for k in os.environ if k.startswith("DCUAV_")]:
        monkeypatch.delenv(key)
    parse = build_parser().parse_args
    with pytest.raises(CliError, match="--auth DIR"):
        router_config(parse(["router", "--allow-remote", "--listen", "tcp/[::]:7447"]))
    with pytest.raises(CliError, match="not a loopback address"):
        router_config(parse(["router", "--insecure", "--listen", "tcp/[::]:7447"]))
    assert "access_control" not in router_config(parse(["router", "--insecure"]))
    with pytest.raises(CliError, match="users.txt: missing"):
        router_config(parse(["router", "--auth", str(tmp_path)]))
    auth.write(tmp_path / "a", ["uav1"])
    cfg = router_config(parse(["router", "--auth", str(tmp_path / "a")]))
    assert cfg["transport"]["auth"]["usrpwd"] == {
        "dictionary_file": str((tmp_path / "a" / "users.txt").resolve())
    }
    assert cfg["access_control"]["default_permission"] == "deny"
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
