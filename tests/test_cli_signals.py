"""Signals as a user (or systemd, docker, ``timeout``) sends them to a running ``copilot``.

Every test runs ``copilot`` as a subprocess in a session of its own and waits for conditions with
deadlines. SIGTERM / SIGINT while a takeover clip is open must leave only closed, verified files,
the statistics file, no traceback, and exit 128 + the signal; a second signal forces a fast exit
that still leaves no file that looks valid and is not; no process of the run outlives it.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import pytest

from copilot.recording.dataset import verify_file

ROOT = Path(__file__).resolve().parents[1]
START_S = 90.0  # a loaded 2-core machine: imports, MuJoCo's process, the first tick [s]
STOP_S = 60.0  # the safe shutdown: the writer finishes its queue, the devices stop [s]


class Copilot:
    """``python -m copilot.cli ARGS`` in its own session, stderr collected line by line."""

    def __init__(self, *args: str, cwd: Path) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "copilot.cli", *args],
            cwd=cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self.out = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._out_reader = threading.Thread(target=self._read_out, daemon=True)
        self._out_reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def _read_out(self) -> None:
        assert self.proc.stdout is not None
        self.out = self.proc.stdout.read()

    @property
    def err(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            if self.proc.poll() is not None:
                raise AssertionError(f"copilot exited ({self.proc.returncode}) before {what}:\n{self.err}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout} s:\n{self.err}")
            time.sleep(0.02)

    def wait_line(self, text: str, timeout: float = START_S) -> None:
        self.wait_for(lambda: any(text in line for line in self.lines), timeout, repr(text))

    def send(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def finish(self, timeout: float = STOP_S) -> int:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"copilot did not exit within {timeout} s of the signal:\n{self.err}") from None
        self._reader.join(10)
        self._out_reader.join(10)
        assert_session_gone(self.proc.pid)
        return rc

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)


def _session_members(sid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[3]) == sid:  # state, ppid, pgrp, session
            out.append(int(d.name))
    return out


def assert_session_gone(sid: int, timeout: float = 15.0) -> None:
    """No process of the run's session (the MuJoCo physics process, ...) is left behind."""
    deadline = time.monotonic() + timeout
    while (left := _session_members(sid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    if left:
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        raise AssertionError(f"processes of the run outlived it (killed now): {left}")


@pytest.fixture
def running():
    started: list[Copilot] = []

    def start(*args: str, cwd: Path) -> Copilot:
        c = Copilot(*args, cwd=cwd)
        started.append(c)
        return c

    yield start
    for c in started:
        if c.proc.poll() is None:
            c.kill()


# Both set-ups raise the watchdog, which a loaded test machine would otherwise trip: the scenario
# must reach its take-over (at 60 % of the run; its clip stays open until the stop at 75 %).
# The default devices: MuJoCo follower and cameras, each a process of its own.
MUJOCO = """
[safety]
watchdog_ms = 2000.0
"""
# Light devices, no child process: quicker to start.
LIGHT = (
    MUJOCO
    + """
[follower]
driver = "kinematic"

[[recording.cameras]]
name = "cam"
source = "pattern"
width = 64
height = 48
"""
)


# The scripted run's length for a signal during its clip [s]: the clip is open from 12 s to 15 s.
# At 10 s (open 6 s to 7.5 s) the scenario's own stop once closed the clip before the signal came,
# on a heavily loaded machine (the clip's file, or the signal's handling, came that late).
CLIP_RUN_S = 20.0


def _open_clip(tmp_path: Path, running, setup: str) -> tuple[Copilot, Path, Path]:
    """A recorded run, at a moment when a takeover clip is open (its file exists and the scenario
    has not stopped it yet)."""
    rec, stats = tmp_path / "rec", tmp_path / "stats.json"
    (tmp_path / "setup.toml").write_text(setup)
    c = running(
        "run",
        "--sim",
        "--headless",
        "--duration",
        str(CLIP_RUN_S),
        "--config",
        "setup.toml",
        "--record",
        str(rec),
        "--stats-json",
        str(stats),
        cwd=tmp_path,
    )
    c.wait_line("take over to TELEOP")
    assert "refused" not in next(line for line in c.lines if "take over to TELEOP" in line), c.err
    clips = rec / "default" / "clips"
    c.wait_for(lambda: any(clips.glob("*.hdf5.tmp")), 10.0, "the clip's .tmp file")
    # Too late to test anything if the scenario's own stop already closed the clip.
    assert not any("stop (HOLD)" in line for line in c.lines), f"the clip closed before the signal:\n{c.err}"
    return c, rec, stats


@pytest.mark.parametrize(
    ("sig", "group"),
    [(signal.SIGTERM, False), (signal.SIGINT, True), (signal.SIGTERM, True)],
    ids=["SIGTERM", "Ctrl-C", "SIGTERM-to-the-group"],
)
def test_signal_while_a_clip_is_open_closes_it_and_writes_the_figures(tmp_path: Path, running, sig: int, group: bool) -> None:
    c, rec, stats = _open_clip(tmp_path, running, MUJOCO if group else LIGHT)
    if group:
        # Ctrl-C: the terminal signals the whole process group; SIGTERM to the group is what
        # systemd's default stop (KillMode=control-group) and `docker stop` of a shell send. The
        # MuJoCo and camera processes get it too; they must not die of it (their owner's shutdown
        # still needs them, and stops them).
        os.killpg(c.proc.pid, sig)
    else:
        c.send(sig)  # kill PID, timeout
    rc = c.finish()
    assert rc == 128 + sig, c.err
    assert "Traceback" not in c.err and "died unexpectedly" not in c.err
    assert f"stopped by {signal.Signals(sig).name}" in c.err
    assert "recorded 1 demo, 1 clip," in c.err  # the summary
    assert not list(rec.rglob("*.tmp")), "an open file was left unclosed"
    files = sorted(rec.rglob("*.hdf5"))
    assert [f.parent.name for f in files] == ["clips", "demos"]
    for f in files:
        assert verify_file(f) == [], f
    with h5py.File(rec / "default" / "clips" / "clip_000001.hdf5", "r") as h:
        # Closed by the shutdown's HOLD, not by the scenario's own stop.
        assert "scenario" not in str(h.attrs["end_reason"]), h.attrs["end_reason"]
    figures = json.loads(stats.read_text(), parse_constant=lambda s: pytest.fail(f"not JSON: {s}"))
    assert figures["stopped_by"] == signal.Signals(sig).name
    assert figures["recording"]["clips"] == 1 and figures["recording"]["error"] == ""
    assert figures["holds"][-1]["reason"] == "shutdown"


def test_a_second_signal_forces_the_exit_and_leaves_no_false_file(tmp_path: Path, running) -> None:
    # The MuJoCo follower: its physics process must not outlive the forced exit either.
    rec, stats = tmp_path / "rec", tmp_path / "stats.json"
    c = running("run", "--sim", "--headless", "--duration", "10", "--record", str(rec), "--stats-json", str(stats), cwd=tmp_path)
    c.wait_line("start recording a demo")
    c.wait_for(lambda: any(rec.rglob("*.hdf5.tmp")), 10.0, "the demo's .tmp file")
    # Two different signals: two of the same kind sent at once would merge into one pending
    # signal. Whichever the process takes first starts the shutdown, the other one forces it.
    # The hang-up goes to the whole group, as a closing terminal sends it.
    os.killpg(c.proc.pid, signal.SIGHUP)
    c.send(signal.SIGTERM)
    rc = c.finish()
    assert rc == 143, c.err
    assert "Traceback" not in c.err
    assert "forced exit" in c.err
    # Whatever the forced exit caught mid-way is a .tmp; every .hdf5 is whole.
    for f in rec.rglob("*.hdf5"):
        assert verify_file(f) == [], f
    if stats.exists():  # written atomically: whole or absent
        json.loads(stats.read_text())


# --------------------------------------------------------------------------------- the console
ANSI = re.compile(rb"\x1b\[[0-9;?<>=]*[ -/]*[@-~]|\x1b[()][A-Za-z0-9]|\x1b[=>]|\x1b\][^\x07]*\x07")


class Console:
    """``copilot tui`` on a pseudo-terminal of its own (80x24), as a person's terminal runs it."""

    def __init__(self, *args: str, cwd: Path) -> None:
        self.master, slave = os.openpty()
        # 80x24 cells of 8x16 pixels, as a terminal emulator reports them.
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 80 * 8, 24 * 16))
        self.cooked = termios.tcgetattr(slave)
        env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": "80", "LINES": "24"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "copilot.cli", "tui", *args],
            cwd=cwd,
            env=env,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            start_new_session=True,
            close_fds=True,
        )
        self.slave = slave
        self.raw = b""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                chunk = os.read(self.master, 65536)
            except OSError:  # EIO: the last holder of the terminal closed it
                return
            if not chunk:
                return
            self.raw += chunk

    @property
    def text(self) -> str:
        return ANSI.sub(b"", self.raw).decode(errors="replace")

    def wait_for(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            if self.proc.poll() is not None:
                raise AssertionError(f"the console exited ({self.proc.returncode}) before {what}:\n{self.text[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout} s:\n{self.text[-3000:]}")
            time.sleep(0.05)

    def press(self, key: str) -> None:
        os.write(self.master, key.encode())

    def finish(self, timeout: float = STOP_S) -> int:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"the console did not exit within {timeout} s:\n{self.text[-3000:]}") from None
        assert_session_gone(self.proc.pid)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)

    def close(self) -> None:
        self.kill()
        for fd in (self.slave, self.master):
            try:
                os.close(fd)
            except OSError:
                pass
        self._reader.join(5)


def _console_recording(tmp_path: Path, setup: str = '[follower]\ndriver = "kinematic"\n') -> tuple[Console, Path]:
    """The console on its terminal, recording a demo."""
    (tmp_path / "setup.toml").write_text(setup)
    rec = tmp_path / "rec"
    con = Console("--config", "setup.toml", "--record", str(rec), cwd=tmp_path)
    try:
        con.wait_for(lambda: b"\x1b[?1049h" in con.raw, START_S, "the console's screen")
        con.wait_for(lambda: "q quit" in con.text, START_S, "the footer's quit at 80x24")
        con.wait_for(lambda: "controller running" in con.text, START_S, "the controller")
        demos = rec / "default" / "demos"
        con.press("r")
        con.wait_for(lambda: any(demos.glob("*.hdf5.tmp")), 30.0, "a demo recording")
        # Steps in it (a demo without a step is discarded by design): the file grows past its
        # empty layout once the devices run and steps are written.
        (tmp,) = demos.glob("*.hdf5.tmp")
        empty = tmp.stat().st_size
        con.wait_for(lambda: tmp.stat().st_size > empty + 16_384, 60.0, "steps in the demo")
    except BaseException:
        con.close()
        raise
    return con, rec


@pytest.mark.parametrize("group", [False, True], ids=["SIGTERM", "SIGTERM-to-the-group"])
def test_console_quits_safely_on_sigterm_and_gives_the_terminal_back(tmp_path: Path, group: bool) -> None:
    sig = signal.SIGTERM
    # To the group: systemd's stop (KillMode=control-group), `docker stop` of a shell.
    con, rec = _console_recording(tmp_path)
    try:
        (os.killpg if group else os.kill)(con.proc.pid, sig)
        rc = con.finish()
        assert rc == 128 + sig, con.text[-3000:]
        screen_off = con.raw.rfind(b"\x1b[?1049l")
        assert screen_off > con.raw.rfind(b"\x1b[?1049h"), "the alternate screen was not left"
        after = ANSI.sub(b"", con.raw[screen_off:]).decode(errors="replace")
        assert "Traceback" not in con.text
        assert f"stopped by {signal.Signals(sig).name}" in after
        assert "recorded 1 demo," in after
        lflag = termios.tcgetattr(con.slave)[3]
        assert lflag & termios.ECHO and lflag & termios.ICANON, "the terminal was left raw"
        assert not list(rec.rglob("*.tmp"))
        files = list(rec.rglob("*.hdf5"))
        assert len(files) == 1 and verify_file(files[0]) == []
    finally:
        con.close()


def _spawned_children(sid: int) -> int:
    """The session's processes started by multiprocessing's "spawn" (the MuJoCo physics, then
    the render process of its cameras; not the resource tracker)."""
    n = 0
    for pid in _session_members(sid):
        try:
            n += b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            pass
    return n


def test_console_quits_on_a_group_sigterm_while_the_render_process_starts(tmp_path: Path) -> None:
    """The MuJoCo follower with its cameras: a TERM to the whole group that lands while the
    render process is starting kills that child before it has read its start-up data. The
    console must still exit (it hung for ever: the start's thread blocked writing to the dead
    child, and the event loop's close waited for that thread)."""
    (tmp_path / "setup.toml").write_text(MUJOCO)
    con = Console("--config", "setup.toml", "--record", str(tmp_path / "rec"), cwd=tmp_path)
    try:
        # The second spawned child is the render process, just started: signal the group now.
        con.wait_for(lambda: _spawned_children(con.proc.pid) >= 2, START_S, "the render process")
        os.killpg(con.proc.pid, signal.SIGTERM)
        rc = con.finish()
        assert rc == 128 + signal.SIGTERM, con.text[-3000:]
        assert "Traceback" not in con.text
        screen_off = con.raw.rfind(b"\x1b[?1049l")
        assert screen_off > con.raw.rfind(b"\x1b[?1049h"), "the alternate screen was not left"
        assert "stopped by SIGTERM" in ANSI.sub(b"", con.raw[screen_off:]).decode(errors="replace")
        lflag = termios.tcgetattr(con.slave)[3]
        assert lflag & termios.ECHO and lflag & termios.ICANON, "the terminal was left raw"
    finally:
        con.close()


def test_a_second_signal_forces_the_console_out_and_gives_the_terminal_back(tmp_path: Path) -> None:
    """The console's forced exit: the terminal restored (the alternate screen left, cooked mode),
    every .hdf5 whole, no traceback, and no process of its session left."""
    con, rec = _console_recording(tmp_path)
    try:
        # Two different signals (two of one kind at once would merge): the hang-up to the whole
        # group, as a closing terminal sends it, then SIGTERM: the second forces the exit.
        os.killpg(con.proc.pid, signal.SIGHUP)
        os.kill(con.proc.pid, signal.SIGTERM)
        rc = con.finish()
        assert rc in (128 + signal.SIGHUP, 128 + signal.SIGTERM), con.text[-3000:]
        assert "Traceback" not in con.text
        assert "forced exit" in con.text, con.text[-3000:]
        screen_off = con.raw.rfind(b"\x1b[?1049l")
        assert screen_off > con.raw.rfind(b"\x1b[?1049h"), "the alternate screen was not left"
        lflag = termios.tcgetattr(con.slave)[3]
        assert lflag & termios.ECHO and lflag & termios.ICANON, "the terminal was left raw"
        for f in rec.rglob("*.hdf5"):
            assert verify_file(f) == [], f
    finally:
        con.close()


# -------------------------------------------------------------------------------- training
def test_sigterm_during_training_leaves_a_whole_checkpoint_or_none(tmp_path: Path, running) -> None:
    from policy.checkpoint import load_checkpoint
    from policy.data import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "d", demos=2, clips=0, steps=30, joints=2, extra_dim=1)
    out = tmp_path / "ckpt" / "base.safetensors"
    # A checkpoint at every step: the signal lands while one is being written, or between two.
    c = running(
        "train",
        "--data",
        "d",
        "--out",
        str(out),
        "--steps",
        "100000",
        "--set",
        "train.checkpoint_every=1",
        "--batch-size",
        "4",
        "--threads",
        "1",
        "--no-progress",
        "--set",
        "model.d_model=16",
        "--set",
        "model.heads=2",
        "--set",
        "model.ff_dim=32",
        "--set",
        "model.enc_layers=1",
        "--set",
        "model.dec_layers=1",
        "--set",
        "model.cvae_layers=1",
        "--set",
        "model.latent_dim=4",
        "--set",
        "model.chunk=4",
        cwd=tmp_path,
    )
    c.wait_for(out.exists, START_S, "the first checkpoint")
    c.send(signal.SIGTERM)
    assert c.finish() == 143, c.err
    assert "Traceback" not in c.err and "stopped by SIGTERM" in c.err
    assert [p.name for p in out.parent.iterdir()] == ["base.safetensors"], "a temporary was left behind"
    assert load_checkpoint(out).meta["step"] >= 1


@pytest.mark.parametrize("hangup", [True, False], ids=["sighup", "no-signal"])
def test_console_whose_terminal_vanishes_quits_safely_and_exits(tmp_path: Path, hangup: bool) -> None:
    """A closed terminal window or a dropped ssh session: the terminal is gone, and SIGHUP comes
    (or does not: a process outside the terminal's foreground group is not sent it). The console
    still holds the arm, closes the open demo and exits 129, although nothing it writes can reach
    a screen any more (Textual's writer would wait on the dead terminal forever)."""
    (tmp_path / "setup.toml").write_text('[follower]\ndriver = "kinematic"\n')
    rec = tmp_path / "rec"
    con = Console("--config", "setup.toml", "--record", str(rec), cwd=tmp_path)
    try:
        con.wait_for(lambda: "controller running" in con.text, START_S, "the controller")
        demos = rec / "default" / "demos"
        con.press("r")
        con.wait_for(lambda: any(demos.glob("*.hdf5.tmp")), 30.0, "a demo recording")
        for fd in (con.slave, con.master):  # the terminal emulator goes away
            os.close(fd)
        con.slave = con.master = -1
        con._reader.join(5)
        if hangup:
            os.kill(con.proc.pid, signal.SIGHUP)  # what the kernel sends the session on a hangup
        rc = con.finish()
        assert rc == 128 + signal.SIGHUP
        assert not list(rec.rglob("*.tmp"))
        files = list(rec.rglob("*.hdf5"))
        assert len(files) == 1 and verify_file(files[0]) == []
    finally:
        con.close()
