"""The leader's serial link: opening the port, the handshake, and a reader that stamps arrivals.

Shared by the driver (:mod:`drivers.leader.serial_leader`) and calibration recording
(:mod:`drivers.leader.calibration`), which both open the device the same way and read its frames.
"""

from __future__ import annotations

import os
import random
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from copilot.errors import ConnectionLost, DeviceTimeout, ProtocolError
from drivers.leader.protocol import (
    PROTOCOL_MINOR,
    PROTOCOL_VERSION,
    Frame,
    Hello,
    Info,
    StateFrame,
    StreamDecoder,
    encode_frame,
)

__all__ = ["Link", "PortReader", "open_link", "serial_port", "PORT_ERRORS", "READ_TIMEOUT_S"]

# Port read timeout [s]: how long the reader blocks when nothing arrives (bounds how fast it stops).
READ_TIMEOUT_S = 0.05
_HELLO_EVERY_S = 0.1
PORT_ERRORS = (OSError, TypeError, ValueError, AttributeError)  # SerialException is an OSError


def serial_port(url: str, baudrate: int, timeout_s: float = READ_TIMEOUT_S) -> Any:
    """Open ``url`` with pyserial (a device path or any pyserial URL) for this protocol.

    Raises:
        ConnectionLost: the port cannot be opened (the message names it and says why).
    """
    import serial  # imported here: copilot's core never needs pyserial

    try:
        # write_timeout=0: writes never block the caller (a full buffer drops the command instead).
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s, write_timeout=0)
    except (serial.SerialException, OSError, ValueError) as err:
        raise ConnectionLost(f"{url}: cannot open the leader's port: {err}") from err


class PortReader:
    """Whatever has arrived on a pyserial-like port; blocks up to the port's timeout when nothing has.

    On pyserial's POSIX ports it reads the file descriptor directly: pyserial's own ``read`` makes
    two selects, two reads and an ioctl per frame, this one select and one read. Other ports (an
    in-memory test port, ``loop://``) go through pyserial's API.
    """

    def __init__(self, port: Any) -> None:
        self.port = port
        self._fd_path = type(port).__module__ == "serial.serialposix"

    def read(self) -> bytes:
        """The bytes that arrived (empty after the timeout or a ``cancel_read``).

        Raises:
            OSError: the port failed (pyserial's SerialException), e.g. the device was unplugged.
        """
        return self._read_fd() if self._fd_path else self._read_port()

    def _read_port(self) -> bytes:
        port = self.port
        data = port.read(port.in_waiting or 1)
        if data:
            rest = port.in_waiting
            if rest:
                data += port.read(rest)
        return data

    def _read_fd(self) -> bytes:
        port = self.port
        fd, abort = port.fd, port.pipe_abort_read_r
        if fd is None:
            raise ConnectionLost("port closed")
        ready, _, _ = select.select([fd, abort], [], [], port.timeout)
        if abort in ready:
            os.read(abort, 1000)  # cancel_read(): the driver is stopping
            return b""
        if not ready:
            return b""
        data = os.read(fd, 65536)
        if not data:  # readable but empty: the other end hung up (as pyserial reports it)
            raise ConnectionLost("device reports readiness to read but returned no data (disconnected?)")
        return data


@dataclass
class Link:
    """An open port after a successful handshake.

    Attributes:
        port: the pyserial port object.
        info: the device's answer to HELLO.
        decoder: the stream decoder of this port's input.
        frames: frames that arrived during the handshake after INFO (state frames, in order).
        arrived_ns: when those frames arrived [ns, monotonic].
    """

    port: Any
    info: Info
    decoder: StreamDecoder
    frames: list[Frame]
    arrived_ns: int

    def __post_init__(self) -> None:
        self._reader = PortReader(self.port)

    def read_frames(self) -> list[Frame]:
        """Frames completed by the next read (blocks up to the port's timeout)."""
        return self.read()[0]

    def read(self) -> tuple[list[Frame], int]:
        """(frames, arrival time [ns]) of the next read; blocks up to the port's timeout.

        Raises:
            OSError: the port failed (pyserial's SerialException), e.g. the device was unplugged.
        """
        data = self._reader.read()
        t = time.monotonic_ns()
        return (self.decoder.feed(data), t) if data else ([], t)

    def write(self, data: bytes) -> bool:
        """Write without blocking; False when the port took less than all of it."""
        n = self.port.write(data)
        return n is None or n == len(data)

    def close(self) -> None:
        """Close the port; never raises."""
        try:
            self.port.close()
        except Exception:  # noqa: BLE001 - closing a port that already went away may fail; it is gone either way
            pass


def open_link(
    url: str,
    baudrate: int,
    *,
    timeout_s: float = 2.0,
    opener: Callable[[], Any] | None = None,
    decoder: StreamDecoder | None = None,
) -> Link:
    """Open the port, say HELLO, and wait for INFO and the first state frame.

    Args:
        url: the port (device path or pyserial URL); used when ``opener`` is None, and in messages.
        baudrate: line rate [baud].
        timeout_s: how long to wait for the device [s].
        opener: returns an open pyserial-like port (tests inject an in-memory or loop transport).
        decoder: the decoder to use (a driver keeps one across reconnects so its counters add up).

    Raises:
        ConnectionLost: the port cannot be opened.
        DeviceTimeout: no INFO and state frame within ``timeout_s``.
        ProtocolError: the device speaks another protocol major version.
    """
    port = opener() if opener is not None else serial_port(url, baudrate)
    dec = decoder if decoder is not None else StreamDecoder()
    dec.restart()
    try:
        return _handshake(port, url, dec, timeout_s)
    except BaseException:
        try:
            port.close()
        except Exception:  # noqa: BLE001 - the original error matters more than a failed close
            pass
        raise


def _handshake(port: Any, url: str, dec: StreamDecoder, timeout_s: float) -> Link:
    try:
        port.reset_input_buffer()  # bytes queued before we opened are from no session of ours
    except PORT_ERRORS:
        pass
    reader = PortReader(port)
    nonce = random.getrandbits(32)
    hello = encode_frame(Hello(nonce=nonce))
    deadline = time.monotonic() + timeout_s
    next_hello = 0.0
    info: Info | None = None
    frames: list[Frame] = []
    while True:
        now = time.monotonic()
        if now > deadline:
            what = "no state frame after INFO" if info is not None else "no answer to HELLO"
            raise DeviceTimeout(f"{url}: {what} within {timeout_s:.1f} s (is it the leader, and powered?)")
        if info is None and now >= next_hello:
            port.write(hello)
            next_hello = now + _HELLO_EVERY_S
        try:
            data = reader.read()
        except PORT_ERRORS as err:
            raise ConnectionLost(f"{url}: the port failed during the handshake: {err}") from err
        t = time.monotonic_ns()
        for f in dec.feed(data) if data else ():
            if isinstance(f, Info) and f.nonce == nonce:
                _check_version(f, url)
                info = f
            elif isinstance(f, StateFrame) and info is not None:
                frames.append(f)
        if info is not None and frames:
            return Link(port, info, dec, frames, t)


def _check_version(info: Info, url: str) -> None:
    if info.version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"{url}: the device speaks leader protocol v{info.version}.{info.minor}, this host speaks "
            f"v{PROTOCOL_VERSION}.{PROTOCOL_MINOR}: update the firmware or copilot so that the major versions match"
        )
