"""systemd notification protocol (sd_notify), written by hand.

A notification is one datagram of ``KEY=VALUE`` lines sent to the AF_UNIX socket named by
``$NOTIFY_SOCKET``; a leading ``@`` names an abstract socket (a NUL byte on the wire).
Without ``$NOTIFY_SOCKET`` (not started by systemd) every call is a no-op. The watchdog
interval comes from ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, which must be ours if set).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class SdNotifier:
    """Sends sd_notify datagrams; silent when not under systemd.

    Parameters
    ----------
    environ : mapping to read ``NOTIFY_SOCKET``/``WATCHDOG_USEC``/``WATCHDOG_PID`` from
        (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        if path.startswith("@"):
            self._address = b"\0" + path[1:].encode()
        elif path:
            self._address = path
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0
        self.watchdog_interval_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec:
            try:
                value = int(usec)
            except ValueError:
                log.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec)
                value = 0
            if value > 0 and (not pid or pid == str(os.getpid())):
                self.watchdog_interval_s = value / 1e6

    @property
    def enabled(self) -> bool:
        """True when ``$NOTIFY_SOCKET`` is set."""
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` lines, e.g. ``notify(READY=1, STATUS="chasing")``.

        Returns True if a datagram was sent. The socket is non-blocking (a receiver that does
        not read must not stall the flight loop). Errors are logged and counted, never
        raised: a broken notify socket must not take the flight service down.
        """
        if self._address is None:
            return False
        payload = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # never block the event loop: a full receive queue drops the notification
                self._sock.setblocking(False)
            self._sock.sendto(payload, self._address)
        except OSError as e:
            self.errors += 1
            if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                log.warning("sd_notify to %r failed (%d so far): %s", self._address, self.errors, e)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify(READY=1, STATUS=status) if status else self.notify(READY=1)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text.replace("\n", " "))

    def stopping(self, status: str = "") -> bool:
        return self.notify(STOPPING=1, STATUS=status) if status else self.notify(STOPPING=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
