"""Errors raised by device drivers and the teleoperation loop (part of the `retarget.errors` tree)."""

from __future__ import annotations

from retarget.errors import WhirlError


class DeviceError(WhirlError):
    """A device could not be opened, stopped answering, or answered with something invalid."""


class NotConnectedError(DeviceError):
    """A device method that needs the device was called before `connect()` or after `disconnect()`."""


class DeviceConnectionError(DeviceError, ConnectionError):
    """Opening or talking to a device failed after the configured retries; the message says how to fix it."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """A device did not answer within its timeout."""


class ProtocolError(DeviceError):
    """A device answered with a malformed packet (bad header, length or CRC) or a hardware error status."""


class SinkFailedError(WhirlError):
    """A loop sink (the session recorder) can no longer keep what the loop sends it: the loop stops and holds."""
