"""HUGSIM's named-pipe protocol, with time-outs.

The simulator writes ``pickle.dumps((obs, info))`` to ``OUT/obs_pipe`` and reads the plan
(a (N, 2) array in HUGSIM's planner frame: x right, y forward) from ``OUT/plan_pipe``; it
writes the string ``'Done'`` to end. Each message is one open-write-close of the FIFO.

This is the one place where the project unpickles data it did not write: HUGSIM's protocol is
pickle-based. The pipes are created with mode 0600 in a folder of the user's, so only the
same user's local processes can write to them; nothing is ever read from the network.
"""

from __future__ import annotations

import errno
import os
import pickle
import select
import stat
import time
from pathlib import Path

import numpy as np

from mpa.errors import MPAError

OBS_PIPE = "obs_pipe"
PLAN_PIPE = "plan_pipe"
DONE = "Done"


class PipeTimeout(MPAError, TimeoutError):
    """The peer did not open, write or read its end of a pipe in time."""


class PeerClosed(MPAError, ConnectionError):
    """The peer closed its end of a pipe without sending a message."""


def make_pipes(folder: str | Path) -> tuple[Path, Path]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name in (OBS_PIPE, PLAN_PIPE):
        p = folder / name
        if p.exists() and not stat.S_ISFIFO(p.stat().st_mode):
            raise MPAError(f"{p} exists and is not a named pipe")
        if not p.exists():
            os.mkfifo(p, 0o600)
        out.append(p)
    return out[0], out[1]


def send(path: Path, message, timeout: float) -> None:
    """Open the FIFO for writing (waiting for a reader up to ``timeout``), write one pickle."""
    data = pickle.dumps(message, protocol=4)
    deadline = time.monotonic() + timeout
    while True:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            break
        except OSError as exc:
            if exc.errno != errno.ENXIO:  # ENXIO: no reader yet
                raise
            if time.monotonic() > deadline:
                raise PipeTimeout(f"{path}: no reader within {timeout:.1f} s") from None
            time.sleep(0.005)
    try:
        os.set_blocking(fd, True)
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
    except BrokenPipeError as exc:
        raise PeerClosed(f"{path}: the reader closed the pipe") from exc
    finally:
        os.close(fd)


def receive(path: Path, timeout: float):
    """Open the FIFO for reading and read one whole message (until the writer closes)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    chunks, deadline, got_writer = [], time.monotonic() + timeout, False
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PipeTimeout(f"{path}: no complete message within {timeout:.1f} s")
            ready, _, _ = select.select([fd], [], [], min(left, 0.05))
            if not ready:
                continue
            chunk = os.read(fd, 1 << 20)
            if chunk:
                chunks.append(chunk)
                got_writer = True
            elif got_writer:
                break  # EOF after data: the writer closed, the message is complete
            else:
                time.sleep(0.005)  # EOF before any writer opened: keep waiting
    finally:
        os.close(fd)
    try:
        return pickle.loads(b"".join(chunks))  # HUGSIM's protocol (see the module docstring)
    except Exception as exc:
        raise PeerClosed(f"{path}: incomplete or invalid message ({exc})") from exc


def ego_plan_to_hugsim(plan: np.ndarray) -> np.ndarray:
    """Our ego frame (x forward, y left) -> HUGSIM's planner frame (x right, y forward)."""
    plan = np.asarray(plan, float)
    return np.stack([-plan[..., 1], plan[..., 0]], -1)


def hugsim_plan_to_ego(plan: np.ndarray) -> np.ndarray:
    plan = np.asarray(plan, float)
    return np.stack([plan[..., 1], -plan[..., 0]], -1)
