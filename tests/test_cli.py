"""The `dcuav` command line as a new user meets it: help for every option, an output directory
checked before a run starts, a viewer refused without a display (and why a viewer failed),
a UAV that honours its join timeout, where a run's files are, ``--report``, and the Makefile's
defaults. Real processes (and real zenoh sessions on loopback), each with a timeout.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

DCUAV = [sys.executable, "-m", "dcuav.common.cli"]
ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 120


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    return env | {"PYTHONUNBUFFERED": "1"} | extra


def dcuav(*args: str, env=None, cwd=ROOT, timeout: float = TIMEOUT_S):
    return subprocess.run(
        [*DCUAV, *args], cwd=cwd, env=env or _env(), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


def _one_error_line(res: subprocess.CompletedProcess) -> str:
    """The single line a bad argument gives (exit 2, no traceback)."""
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


# ---------------------------------------------------------------------------------------------
# Help
def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command words, parser) of `parser` and of every sub-command below it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _undocumented(parser: argparse.ArgumentParser) -> list[str]:
    missing = []
    for path, p in _commands(parser):
        groups = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if path and not groups and not p.description:  # a command that runs something
            missing.append(f"dcuav {' '.join(path)}: no description")
        for action in p._actions:
            if action not in groups and not action.help:
                name = "/".join(action.option_strings) or action.dest
                missing.append(f"dcuav {' '.join(path)} {name}: no help")
    return missing


def test_every_option_of_every_command_has_help():
    from dcuav.common.cli import build_parser

    assert _undocumented(build_parser()) == []
    # The check itself finds an option without help and a command without description.
    bad = argparse.ArgumentParser(prog="dcuav")
    sub = bad.add_subparsers().add_parser("x", help="x")
    sub.add_argument("--port", type=int)
    assert _undocumented(bad) == ["dcuav x: no description", "dcuav x --port: no help"]


def test_run_help_says_that_no_gcu_needs_in_process():
    out = dcuav("run", "--help")
    assert out.returncode == 0
    text = " ".join(out.stdout.split())  # argparse wraps the help text
    assert "--no-gcu approve every plan unchecked (a baseline; with --in-process only)" in text
    assert "--report" in text


# ---------------------------------------------------------------------------------------------
# The output directory: checked before anything starts, one line naming it and the problem.
@pytest.fixture
def immutable_dir(tmp_path):
    """A directory nobody may write in, root included (``chattr +i``); skip where the file
    system or the privileges do not allow it."""
    path = tmp_path / "immutable"
    path.mkdir()
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(path)], capture_output=True).returncode:
        pytest.skip("chattr +i is not available here")
    try:
        yield path
    finally:
        subprocess.run([chattr, "-i", str(path)], check=True)


RUNTIMES = pytest.mark.parametrize(
    "runtime", [[], ["--in-process"]], ids=["multiprocess", "in-process"]
)


@RUNTIMES
def test_an_out_at_or_under_a_file_fails_at_once_naming_it(runtime, tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a directory\n")
    for out, words in [
        (a_file, f"--out {a_file}: exists and is not a directory"),
        (a_file / "run", f"--out {a_file / 'run'}: {a_file} is not a directory"),
    ]:
        started = time.monotonic()
        assert words in _one_error_line(dcuav("run", "case1", *runtime, "--out", str(out)))
        assert time.monotonic() - started < 30  # refused before the flight, not after it
    assert a_file.read_text() == "not a directory\n"


@RUNTIMES
def test_an_out_nobody_may_write_in_fails_at_once_naming_it(runtime, immutable_dir):
    line = _one_error_line(dcuav("run", "case1", *runtime, "--out", str(immutable_dir)))
    assert f"--out {immutable_dir}: cannot write in this directory" in line
    assert list(immutable_dir.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [["gcu", "case1", "--out"], ["record", "case1", "--out"]],
    ids=["gcu", "record"],
)
def test_the_services_check_their_out_first(args, tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    out = a_file / ("run" if args[0] == "gcu" else "recording.rrd")
    line = _one_error_line(dcuav(*args, str(out), "--connect", "tcp/127.0.0.1:9"))
    assert str(a_file) in line and "is not a directory" in line, line


# ---------------------------------------------------------------------------------------------
# The viewer
@RUNTIMES
def test_viewer_without_a_display_is_refused_before_the_run(runtime, tmp_path):
    env = {k: v for k, v in _env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    res = dcuav("run", "case1", *runtime, "--viewer", "--out", str(tmp_path / "out"), env=env)
    line = _one_error_line(res)
    assert "needs a display" in line and "DISPLAY" in line and "--serve" in line, line
    assert not (tmp_path / "out").exists()  # nothing started, nothing written


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_viewer_that_fails_is_reported_with_what_it_said(tmp_path, monkeypatch):
    """A stand-in for the rerun binary (`RERUN_CLI_PATH`) that fails at start as a viewer does
    without a usable display: the error quotes the end of its stderr."""
    from dcuav.common.runtime.logger import LoggerError, start_viewer

    fake = tmp_path / "rerun"
    fake.write_text(
        "#!/bin/sh\necho 'starting the viewer' >&2\n"
        "echo 'Error: Failed to open display :99 (no X server)' >&2\nexit 1\n"
    )
    fake.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setenv("DISPLAY", ":99")
    with pytest.raises(LoggerError) as err:
        start_viewer(port=_free_port())
    text = str(err.value)
    assert "rerun exited with code 1 before listening" in text
    assert "Failed to open display :99 (no X server)" in text, text


# ---------------------------------------------------------------------------------------------
# A UAV with no GCU: bounded by its join timeout, one clean line.
def test_a_uav_without_a_gcu_gives_up_within_its_join_timeout(tmp_path):
    endpoint = f"unixsock-stream/{tmp_path}/nobody.sock"
    started = time.monotonic()
    res = dcuav("uav", "case2", "--id", "uav1", "--connect", endpoint, "--join-timeout", "2")
    elapsed = time.monotonic() - started
    assert res.returncode == 3, res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines == [
        f"dcuav uav uav1: no GCU within 2 s: nothing accepted a connection at {endpoint} "
        "(is the GCU, or its router, up?)"
    ], res.stderr
    assert ".rs:" not in res.stdout + res.stderr  # none of zenoh's source locations
    # The timeout plus the process's start (imports, kernels from the cache: ~1-2 s here, up
    # to several on two busy cores); it was 10 s (zenoh's connect timeout) plus that.
    assert 2.0 <= elapsed < 2.0 + 6.0, elapsed


# ---------------------------------------------------------------------------------------------
# The end of a run: where its files are, and --report.
def test_a_run_names_its_files_and_the_command_that_shows_the_recording(tmp_path):
    pytest.importorskip("rerun")
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    res = dcuav("run", "case1", "--in-process", "--out", str(out), "--report")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    rerun = Path(sys.executable).parent / "rerun"
    shown = os.path.relpath(rerun, ROOT) if rerun.is_relative_to(ROOT) else str(rerun)
    assert f"summary:   {out / 'summary.json'}" in lines
    assert f"flown:     {out / 'flown.csv'}" in lines
    recording = out / "recording.rrd"
    assert f"recording: {recording}  (view it: {shown} {recording})" in lines, res.stdout
    figures = sorted((out / "report").glob("*.png"))
    assert figures and f"report:    {len(figures)} figures in {out / 'report'}" in lines
    assert recording.stat().st_size > 0 and (out / "flown.csv").is_file()


# ---------------------------------------------------------------------------------------------
# The Makefile
@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_run_writes_into_a_folder_named_after_the_scenario():
    def run_line(*assignments: str) -> str:
        # Outside any make of ours (`make test` runs this): no inherited MAKEFLAGS or level, and
        # no "Entering directory" lines.
        env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
        res = subprocess.run(
            ["make", "--no-print-directory", "-n", "run", *assignments], cwd=ROOT, env=env,
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        return res.stdout.strip().splitlines()[-1]

    assert run_line().endswith("dcuav run case2 --out runs/case2")
    assert run_line("SCENARIO=crossing").endswith("dcuav run crossing --out runs/crossing")
    assert run_line("SCENARIO=crossing", "OUT=/tmp/x").endswith("--out /tmp/x")
