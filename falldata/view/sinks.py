"""Where a recording goes: an .rrd file, a running Rerun viewer (gRPC), a spawned viewer, or memory."""

from __future__ import annotations

import os
import shutil
import socket
import sys
from pathlib import Path
from urllib.parse import urlparse

from falldata.errors import FalldataError

DEFAULT_VIEWER_PORT = 9876


def grpc_url(connect: str) -> str:
    """A --connect value as a Rerun gRPC URL (host:port -> rerun+http://host:port/proxy)."""
    return connect if "://" in connect else f"rerun+http://{connect}/proxy"


def check_listening(url: str) -> None:
    """Fail now, in one line, rather than with the gRPC sink's background retries."""
    parsed = urlparse(url.replace("rerun+", "", 1))
    host, port = parsed.hostname or "127.0.0.1", parsed.port or DEFAULT_VIEWER_PORT
    try:
        with socket.create_connection((host, port), timeout=1.0):
            pass
    except OSError:
        raise FalldataError(f"no Rerun viewer listening at {url} (start one with `rerun`, or use --save)") from None


def _spawn(rec, blueprint) -> None:
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise FalldataError("no display to open the Rerun viewer on: use --save out.rrd or --connect URL")
    old_path = os.environ.get("PATH", "")
    venv_bin = str(Path(sys.executable).parent)
    if shutil.which("rerun") is None and (Path(venv_bin) / "rerun").exists():
        os.environ["PATH"] = venv_bin + os.pathsep + old_path   # `falldata` run without activating its venv
    try:
        rec.spawn(default_blueprint=blueprint)
    except Exception as exc:
        raise FalldataError(f"cannot start the Rerun viewer ({str(exc).splitlines()[0]})") from None
    finally:
        os.environ["PATH"] = old_path


def open_sinks(rec, file_path: Path | None, url: str | None, spawn: bool, blueprint):
    """Route the recording: a file and/or a viewer at `url`, else a spawned viewer, else memory."""
    import rerun as rr

    if file_path is not None:
        rec.set_sinks(rr.FileSink(str(file_path)), *([rr.GrpcSink(url)] if url else []), default_blueprint=blueprint)
    elif url:
        rec.connect_grpc(url, default_blueprint=blueprint)
    elif spawn:
        _spawn(rec, blueprint)
    else:
        return rec.memory_recording()       # nowhere to send it: only build (and time) the recording
    return None
