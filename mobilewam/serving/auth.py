"""Who may connect: loopback binds may go without a token, any other bind needs one (``Authorization: Bearer``
at the handshake, compared in constant time). Pure stdlib."""
from __future__ import annotations

import hmac
import ipaddress
import socket
from typing import Any

MIN_TOKEN_CHARS = 8


def is_loopback_host(host: str) -> bool:
    """True only if every address ``host`` names is a loopback address ("" and 0.0.0.0 / :: are not)."""
    if host in ("", "0.0.0.0", "::"):
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass  # not an IP literal: resolve the name (local resolver only, /etc/hosts on this machine)
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except socket.gaierror as e:
        raise ValueError(f"cannot resolve bind host {host!r}: {e}") from e
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)


def token_required(host: str, require_token: bool = False) -> bool:
    """The auth rule: a token is required unless the server is bound to loopback (or asked to require one)."""
    return bool(require_token) or not is_loopback_host(host)


def check_bind(host: str, token: str | None, require_token: bool = False) -> bool:
    """Validate (host, token) before binding; returns whether the token is enforced on every handshake."""
    if token is not None and len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"token must have at least {MIN_TOKEN_CHARS} characters")
    if token_required(host, require_token) and not token:
        why = "require_token is set" if require_token else f"host {host!r} is not a loopback address"
        raise ValueError(f"refusing to serve without a token: {why}; pass --token or set MOBILEWAM_SERVE_TOKEN")
    return bool(token)


def token_ok(headers: Any, token: str) -> bool:
    """Exactly one ``Authorization: Bearer <token>`` header, compared in constant time."""
    values = headers.get_all("Authorization") if headers is not None else []
    if len(values) != 1:
        return False
    return hmac.compare_digest(values[0].encode("utf-8", "replace"), f"Bearer {token}".encode())
