import os
import socket
import sys
from pathlib import Path

# pymavlink picks its MAVLink version at import: the tests listen with MAVLink 2 like the daemon.
os.environ.setdefault("MAVLINK20", "1")

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path | None:
    """The shared data folder: ../shared beside the repo (CI), else /work/shared."""
    for cand in (REPO.parent / "shared", Path("/work/shared")):
        if cand.is_dir():
            return cand
    return None


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def companion_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]
