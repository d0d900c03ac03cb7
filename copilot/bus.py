"""The state bus: typed topics with latest-value reads and async subscriptions.

A publisher never waits: each subscriber has a bounded queue, and when a slow subscriber's queue is
full its oldest message is dropped (and counted) to make room. Reads of the latest value cost a
field access. The bus lives on one event loop; ``publish_threadsafe`` hands a message over from a
driver thread.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, fields
from typing import Generic, TypeVar

from copilot.messages import (
    CameraFrame,
    Fault,
    FinetuneStatus,
    FollowerCommand,
    FollowerState,
    Hold,
    LeaderCommand,
    LeaderState,
    LoopStats,
    MapState,
    ModeChange,
    OperatorCommand,
    RecorderStatus,
)

__all__ = ["Topic", "Subscription", "Bus"]

T = TypeVar("T")


class Subscription(Generic[T]):
    """A subscriber's bounded inbox on one topic; iterate it with ``async for``.

    Attributes:
        dropped: messages discarded because this subscriber fell behind.
    """

    def __init__(self, topic: Topic[T], maxsize: int) -> None:
        self._topic = topic
        self._items: deque[T] = deque()
        self._maxsize = maxsize
        self._waiter: asyncio.Future[None] | None = None
        self.dropped = 0
        self.closed = False

    def _push(self, msg: T) -> None:
        if len(self._items) >= self._maxsize:
            self._items.popleft()
            self.dropped += 1
        self._items.append(msg)
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def get_nowait(self) -> T | None:
        """The oldest queued message, or None when the inbox is empty."""
        return self._items.popleft() if self._items else None

    def drain(self) -> list[T]:
        """Every queued message, oldest first, emptying the inbox."""
        out = list(self._items)
        self._items.clear()
        return out

    async def get(self) -> T:
        """Wait for the next message."""
        while not self._items:
            if self.closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()

    def __aiter__(self) -> AsyncIterator[T]:
        return self

    async def __anext__(self) -> T:
        return await self.get()

    def close(self) -> None:
        """Stop receiving; a pending ``get`` ends the iteration."""
        self.closed = True
        self._topic._remove(self)
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def __enter__(self) -> Subscription[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Topic(Generic[T]):
    """One named stream of messages of one type.

    Attributes:
        name: the topic's name.
        count: messages published since start.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.count = 0
        self._latest: T | None = None
        self._subs: list[Subscription[T]] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    def publish(self, msg: T) -> None:
        """Make ``msg`` the latest value and queue it for every subscriber; never blocks."""
        self._latest = msg
        self.count += 1
        for sub in self._subs:
            sub._push(msg)

    def publish_threadsafe(self, msg: T, loop: asyncio.AbstractEventLoop) -> None:
        """Publish from another thread: the message is handed to ``loop``'s thread."""
        loop.call_soon_threadsafe(self.publish, msg)

    def latest(self) -> T | None:
        """The most recent message, or None before the first."""
        return self._latest

    def subscribe(self, maxsize: int = 1024) -> Subscription[T]:
        """A new subscription that receives every message published from now on."""
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        sub: Subscription[T] = Subscription(self, maxsize)
        self._subs.append(sub)
        return sub

    def _remove(self, sub: Subscription[T]) -> None:
        if sub in self._subs:
            self._subs.remove(sub)

    @property
    def subscribers(self) -> int:
        """Number of live subscriptions."""
        return len(self._subs)


def _topic(name: str) -> object:
    return field(default_factory=lambda: Topic(name))


@dataclass
class Bus:
    """Every topic of the controller, by name, each typed by its message.

    ``teleop_command`` and ``policy_command`` are both computed and published on every tick; the
    arbiter forwards exactly one of them as ``follower_command``.
    """

    leader_state: Topic[LeaderState] = _topic("leader_state")  # type: ignore[assignment]
    follower_state: Topic[FollowerState] = _topic("follower_state")  # type: ignore[assignment]
    teleop_command: Topic[FollowerCommand] = _topic("teleop_command")  # type: ignore[assignment]
    policy_command: Topic[FollowerCommand] = _topic("policy_command")  # type: ignore[assignment]
    follower_command: Topic[FollowerCommand] = _topic("follower_command")  # type: ignore[assignment]
    leader_command: Topic[LeaderCommand] = _topic("leader_command")  # type: ignore[assignment]
    mode: Topic[ModeChange] = _topic("mode")  # type: ignore[assignment]
    operator: Topic[OperatorCommand] = _topic("operator")  # type: ignore[assignment]
    faults: Topic[Fault] = _topic("faults")  # type: ignore[assignment]
    holds: Topic[Hold] = _topic("holds")  # type: ignore[assignment]
    loop_stats: Topic[LoopStats] = _topic("loop_stats")  # type: ignore[assignment]
    map_state: Topic[MapState] = _topic("map_state")  # type: ignore[assignment]
    camera: Topic[CameraFrame] = _topic("camera")  # type: ignore[assignment]
    recorder: Topic[RecorderStatus] = _topic("recorder")  # type: ignore[assignment]
    finetune: Topic[FinetuneStatus] = _topic("finetune")  # type: ignore[assignment]

    def topics(self) -> dict[str, Topic[object]]:
        """Every topic by name (for a recorder that subscribes to all of them)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
