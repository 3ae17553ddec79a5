"""MAVLink 2 signing: the key file, and the signing timestamp kept across restarts.

pymavlink signs and checks (``conn.setup_signing(key, sign_outgoing=True,
allow_unsigned_callback=cb, initial_timestamp=ts, link_id=n)``) but stores nothing: the key
and the last timestamp are the application's (FIELD-NOTES). This module holds both.

Key file (``load_signing_key``), one of:

* exactly 32 bytes not ending in a newline: the raw key;
* 64 hexadecimal characters (surrounding whitespace/newline allowed): the key in hex;
* otherwise its first line is a passphrase and the key is ``SHA-256(passphrase)``, as
  MAVProxy's ``signing setup PASSPHRASE`` does (MAVProxy encodes the passphrase as ASCII;
  here UTF-8, identical for ASCII passphrases).

The file must not be readable nor writable by group or others (mode 0600, 0400 or
stricter), or it is refused with ``PermissionError``. ``credential:NAME`` (or
``credential=NAME``) reads ``$CREDENTIALS_DIRECTORY/NAME``, where systemd puts a
``LoadCredential=NAME:/etc/...`` file (mode 0400, owned by the service user).

Timestamp: 10 us units since 2015-01-01 00:00:00 UTC (1420070400 Unix). A signer must never
reuse or go back: a peer that saw a stream's timestamp rejects lower ones. On start the
timestamp is ``max(persisted + 1, now-based)``; while running the bridge raises it to the
now-based value every tick (pymavlink only adds 1 per signed message), and writes it
periodically and on close, atomically (temp file, fsync, rename). A periodic write stores the
timestamp *plus the time to the next write with a margin* (``PERSIST_LEAD_S``), so that a
crash between writes cannot bring a restart with a wrong (early) wall clock below a
timestamp already used; a clean close stores the exact value.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import time
from pathlib import Path
from typing import Callable

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # 10 us units
KEY_LEN = 32
PERSIST_INTERVAL_S = 10.0
PERSIST_LEAD_S = 2 * PERSIST_INTERVAL_S + 5.0
MAX_TIMESTAMP = (1 << 48) - 1  # 6 bytes on the wire

_HEX64 = re.compile(rb"\s*([0-9a-fA-F]{64})\s*")


class SigningKeyError(ValueError):
    """The key file exists but does not hold a usable key."""


def resolve_key_path(spec: str | os.PathLike) -> Path:
    """``credential:NAME`` / ``credential=NAME`` -> ``$CREDENTIALS_DIRECTORY/NAME``; else the path."""
    text = os.fspath(spec)
    for prefix in ("credential:", "credential="):
        if text.startswith(prefix):
            name = text[len(prefix):]
            if not name or "/" in name or name in (".", ".."):
                raise SigningKeyError(f"bad credential name {name!r}")
            cred_dir = os.environ.get("CREDENTIALS_DIRECTORY")
            if not cred_dir:
                raise SigningKeyError(
                    f"{text!r}: $CREDENTIALS_DIRECTORY is not set (systemd LoadCredential=)"
                )
            return Path(cred_dir) / name
    return Path(text)


def key_from_bytes(data: bytes) -> bytes:
    """The 32-byte key a key file's content stands for (see module docstring)."""
    if len(data) == KEY_LEN and not data.endswith(b"\n"):
        return bytes(data)
    m = _HEX64.fullmatch(data)
    if m:
        return bytes.fromhex(m.group(1).decode("ascii"))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SigningKeyError(
            f"key file holds {len(data)} bytes: neither a 32-byte raw key, 64 hex characters"
            " nor a UTF-8 passphrase line"
        ) from e
    lines = text.splitlines()
    passphrase = lines[0].strip() if lines else ""
    if not passphrase:
        raise SigningKeyError("key file is empty (no passphrase on its first line)")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(spec: str | os.PathLike) -> bytes:
    """Read a 32-byte signing key from ``spec`` (a path or ``credential:NAME``).

    Raises ``FileNotFoundError``, ``PermissionError`` (mode allows group/other access, with
    the fix in the message) or ``SigningKeyError`` (content).
    """
    path = resolve_key_path(spec)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{path}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise PermissionError(
                f"{path}: signing key file has mode {mode:04o}; it must not be accessible by"
                f" group or others (run: chmod 600 {path})"
            )
        chunks = []
        while True:
            b = os.read(fd, 4096)
            if not b:
                break
            chunks.append(b)
            if sum(map(len, chunks)) > 65536:
                raise SigningKeyError(f"{path}: too large for a key file")
    finally:
        os.close(fd)
    return key_from_bytes(b"".join(chunks))


def unix_to_signing_timestamp(unix_s: float) -> int:
    return int(max(unix_s - SIGNING_EPOCH_UNIX_S, 0.0) * TICKS_PER_S)


class SigningTimestampStore:
    """The last signing timestamp in a small JSON state file, replaced atomically."""

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = Path(path) if path is not None else None
        self.writes = 0
        self.write_errors = 0
        self.last_error: str | None = None

    def load(self) -> int | None:
        if self.path is None:
            return None
        try:
            data = json.loads(self.path.read_text(encoding="ascii"))
            ts = int(data["timestamp"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.last_error = f"unreadable signing state {self.path}: {e}"
            return None
        return ts if 0 <= ts <= MAX_TIMESTAMP else None

    def initial_timestamp(self, unix_time_s: Callable[[], float] = time.time) -> int:
        """``max(persisted + 1, now-based)``: never below a timestamp already used."""
        now_ts = unix_to_signing_timestamp(unix_time_s())
        persisted = self.load()
        return now_ts if persisted is None else max(persisted + 1, now_ts)

    def save(self, timestamp: int, *, allow_lower: bool = False) -> bool:
        """Write ``timestamp`` atomically. Never raises.

        Without ``allow_lower`` the stored value never decreases (periodic writes store a
        value ahead of use); a clean close passes ``allow_lower=True`` with the exact next
        timestamp, so that restarts do not accumulate the lead.
        """
        if self.path is None:
            return False
        timestamp = min(int(timestamp), MAX_TIMESTAMP)
        prev = None if allow_lower else self.load()
        if prev is not None and prev > timestamp:
            timestamp = prev
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, json.dumps({"timestamp": timestamp}).encode("ascii") + b"\n")
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            try:
                dfd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
            except OSError:
                pass
        except OSError as e:
            self.write_errors += 1
            self.last_error = f"write {self.path}: {e}"
            try:
                tmp.unlink()
            except OSError:
                pass
            return False
        self.writes += 1
        return True
