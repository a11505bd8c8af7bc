"""Start a rerun viewer, or rerun's gRPC server where no window can open, listening on one address.

rerun-sdk's own ``spawn`` takes no bind address: the viewer it starts listens for gRPC on ``0.0.0.0``,
every interface of the machine. The ``rerun`` command line has ``--bind``, so erl starts the viewer
through it (:func:`spawn_viewer`), for live logging (:class:`erl.logging.RerunLogger`) and for replays
(``erl.replay``).
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["DEFAULT_BIND", "DEFAULT_PORT", "has_display", "check_bind", "grpc_url", "viewer_command",
           "spawn_viewer"]

#: where a spawned viewer listens unless told otherwise: this machine only
DEFAULT_BIND = "127.0.0.1"
#: rerun's default gRPC port
DEFAULT_PORT = 9876


def has_display() -> bool:
    """Whether a window can open: always on macOS and Windows, on Linux with X11 or Wayland."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_bind(bind: str, key: str = "bind") -> str:
    """``bind`` if it is an IP address literal (what ``rerun --bind`` takes), else a ``ValueError``
    that names ``key`` and the value."""
    try:
        ipaddress.ip_address(str(bind))
    except ValueError:
        raise ValueError(f"{key} must be an IP address: 127.0.0.1 (this machine only, the default) or the "
                         f"address of one interface, or 0.0.0.0 / :: (every interface); got {bind!r}") from None
    return str(bind)


def _connect_host(bind: str) -> str:
    """Where this machine reaches a server listening on ``bind`` (every interface: loopback)."""
    ip = ipaddress.ip_address(bind)
    return "127.0.0.1" if ip.is_unspecified else str(ip)


def grpc_url(bind: str, port: int) -> str:
    """The URL a logger on this machine streams to a viewer listening on ``bind:port``."""
    host = _connect_host(bind)
    host = f"[{host}]" if ":" in host else host
    return f"rerun+http://{host}:{int(port)}/proxy"


def viewer_command(bind: str = DEFAULT_BIND, port: int = DEFAULT_PORT, path: str | Path | None = None, *,
                   serve_only: bool = False) -> list[str]:
    """The ``rerun`` command line of :func:`spawn_viewer`.

    Args:
        bind: address the gRPC server listens on; any non-loopback address exposes the port to the network.
        port: its port.
        path: a finished recording to open; ``None``: wait for a live stream.
        serve_only: rerun's gRPC server alone (``--serve-grpc``), no window: it needs no display and keeps
            the stream for a viewer that connects later (``rerun --connect``).
    """
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    if serve_only:
        cmd.append("--serve-grpc")
    cmd += ["--bind", check_bind(bind), "--port", str(int(port))]
    if path is not None:
        cmd.append(str(path))
    elif not serve_only:
        cmd.append("--expect-data-soon")
    return cmd


def spawn_viewer(path: str | Path | None = None, bind: str = DEFAULT_BIND, port: int = DEFAULT_PORT, *,
                 serve_only: bool = False, wait: float = 0.0) -> subprocess.Popen:
    """Start ``rerun`` (:func:`viewer_command`) in a session of its own, so it outlives an interrupted run.

    Args:
        path, bind, port, serve_only: see :func:`viewer_command`.
        wait (float): seconds to wait until the port accepts connections (0: return at once).

    Raises:
        RuntimeError: ``rerun`` exited, or did not listen within ``wait`` seconds (it is then stopped).
    """
    cmd = viewer_command(bind, port, path, serve_only=serve_only)
    proc = subprocess.Popen(cmd, start_new_session=True)
    if wait > 0:
        _wait_listening(proc, cmd, _connect_host(bind), int(port), wait)
    return proc


def _wait_listening(proc: subprocess.Popen, cmd: list[str], host: str, port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"{' '.join(cmd)} exited with code {proc.returncode} before listening on "
                               f"{host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            pass
        if time.monotonic() > deadline:
            proc.terminate()
            raise RuntimeError(f"{' '.join(cmd)} was not listening on {host}:{port} after {timeout:.0f} s")
        time.sleep(0.1)
