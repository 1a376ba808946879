"""Whether this machine can serve the browser UI on a host address (checked before viser starts).

viser's server retries every `OSError` of its bind on the next port, without end: an address that is not this
machine's (or no address at all) would hang the command with nothing printed. So the address is bound once here.
"""

from __future__ import annotations

import socket

from retarget.errors import ConfigError


def check_host(host: str) -> None:
    """ConfigError unless a TCP socket can be bound on `host` (any port)."""
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(
            f"UI host {host!r} is no address this machine knows ({exc}); e.g. 127.0.0.1 or 0.0.0.0"
        ) from None
    last: OSError | None = None
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as s:
            try:
                s.bind(addr)
                return
            except OSError as exc:
                last = exc
    raise ConfigError(f"cannot serve the UI on {host}: {last} (give an address of this machine, e.g. 127.0.0.1)")
