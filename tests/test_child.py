"""The device child processes' shared life (copilot.child): start-up errors, the stop request,
what closes at the end, and one request answered; on real pipes and processes."""

from __future__ import annotations

import multiprocessing as mp
import threading
from multiprocessing.connection import Connection
from typing import Any

import pytest

from copilot.child import Opened, answer_request, await_reply, await_start, serve_child, shut_down
from copilot.errors import ConfigError, DeviceError


class _Thing:
    """Something the set-up makes that must be closed at the end (a shared-memory block)."""

    def __init__(self, closed: Any) -> None:
        self.closed = closed

    def close(self) -> None:
        self.closed.set()


def _working_child(conn: Connection, closed: Any) -> None:
    stop = threading.Event()

    def open_(made: list) -> Opened:
        made.append(_Thing(closed))
        return Opened("hello", stop.set, lambda: (stop.wait(), "summary")[1])

    serve_child(conn, "test", open_)


def _failing_child(conn: Connection, closed: Any) -> None:
    def open_(made: list) -> Opened:
        made.append(_Thing(closed))  # made before the failure: still closed
        raise ConfigError("no such device")

    serve_child(conn, "test", open_)


def _start(target: Any) -> tuple[Connection, mp.process.BaseProcess, Any]:
    ctx = mp.get_context("spawn")
    ours, theirs = ctx.Pipe()
    closed = ctx.Event()
    proc = ctx.Process(target=target, args=(theirs, closed), daemon=True)
    proc.start()
    theirs.close()
    return ours, proc, closed


def test_a_child_opens_works_until_told_to_stop_and_closes_what_it_made() -> None:
    conn, proc, closed = _start(_working_child)
    try:
        assert await_start(conn, proc, "test child", timeout=60.0, join_s=5.0) == "hello"
        assert not closed.is_set()
        conn.send("shutdown")
        assert await_reply(conn, "closed", 60.0) == (True, "summary")
        proc.join(30.0)
        assert proc.exitcode == 0 and closed.is_set()
    finally:
        shut_down(conn, proc, 5.0)


def test_a_failed_set_up_reaches_the_owner_as_its_own_exception_and_still_closes() -> None:
    conn, proc, closed = _start(_failing_child)
    try:
        with pytest.raises(ConfigError, match="no such device"):
            await_start(conn, proc, "test child", timeout=60.0, join_s=5.0)
        proc.join(30.0)
        assert proc.exitcode == 0 and closed.is_set()
    finally:
        shut_down(conn, proc, 5.0)


def test_answer_request_replies_ok_or_the_error_and_says_when_the_owner_is_gone() -> None:
    owner, child = mp.Pipe()

    def handle(op: str, args: tuple[Any, ...]) -> Any:
        if op == "add":
            return sum(args)
        raise DeviceError(f"unknown request {op!r}")

    owner.send((1, "add", (2, 3)))
    assert answer_request(child, handle) == "add"
    assert owner.recv() == (1, "ok", 5)
    owner.send((2, "fly", ()))
    assert answer_request(child, handle) == "fly"
    rid, status, err = owner.recv()
    assert (rid, status) == (2, "error") and isinstance(err, DeviceError) and "fly" in str(err)
    owner.close()
    assert answer_request(child, handle) is None
    child.close()
