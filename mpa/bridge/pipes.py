"""HUGSIM's named-pipe protocol, with time-outs, ownership checks and a size cap.

The simulator writes ``pickle.dumps((obs, info))`` to ``OUT/obs_pipe`` and reads the plan
(a (N, 2) array in HUGSIM's planner frame: x right, y forward) from ``OUT/plan_pipe``; it
writes the string ``'Done'`` to end. Each message is one open-write-close of the FIFO.

Unpickling: this module is the one place in the project that unpickles bytes another process
wrote (HUGSIM's protocol is pickle-based; ``data.pkl`` is read by the same restricted
unpickler, see ``mpa.records.hugsim_format``). It does so only under three guards:

1. **Safe pipes.** Before every open, ``verify_folder`` and ``verify_pipe`` check (with
   ``lstat``, never following a symlink) that the folder is a directory owned by the current
   user and not writable by group or others (or, if it is, sticky), and that each pipe is a
   FIFO owned by the current user and not writable by group or others. The pipe is then
   opened with ``O_NOFOLLOW`` and the open descriptor is checked again with ``fstat`` (same
   inode, still a FIFO, same owner, same mode), which closes the race between the check and
   the open. Pipes we create get mode 0600 (``mkfifo`` then ``chmod``, so neither a wide nor
   a narrow umask changes it). Anything else is refused with ``UnsafePipe`` naming the path
   and the failed check: another local user who pre-creates world-writable pipes can no
   longer feed us a pickle.
2. **Restricted unpickler.** Messages are rebuilt by the same allow-list unpickler as
   ``data.pkl`` (plain containers, str / numbers, NumPy arrays and scalars); any other global
   is refused, so even a message that reaches us cannot name a callable.
3. **Size cap.** One message may hold at most ``max_bytes`` (default 64 MiB,
   ``--max-message-mb`` on ``mpa agent serve-hugsim``); a larger one is refused with
   ``MessageTooLarge`` instead of being buffered.

Nothing is ever read from the network.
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
DEFAULT_MAX_MESSAGE_BYTES = 64 << 20  # one (obs, info) of six 900x1600 RGB frames is ~26 MiB
_CHUNK = 1 << 20


class PipeTimeout(MPAError, TimeoutError):
    """The peer did not open, write or read its end of a pipe in time."""


class PeerClosed(MPAError, ConnectionError):
    """The peer closed its end of a pipe without sending a message."""


class UnsafePipe(MPAError):
    """A pipe or its folder could be written by another user (or is not what it should be)."""


class MessageTooLarge(MPAError):
    """One message on a pipe exceeded the configured size limit."""


def _mode(st: os.stat_result) -> str:
    return f"{stat.S_IMODE(st.st_mode):04o}"


def _owner_problem(st: os.stat_result) -> str | None:
    uid = os.geteuid()
    if st.st_uid != uid:
        return f"owned by uid {st.st_uid}, not by the current user (uid {uid})"
    return None


def verify_folder(folder: str | Path) -> os.stat_result:
    """Refuse a pipe folder that another user could write to (or swap entries in)."""
    folder = Path(folder)
    try:
        st = os.stat(folder)  # the folder the user named, symlink or not: its target is checked
    except FileNotFoundError:
        raise UnsafePipe(f"{folder}: pipe folder does not exist") from None
    except OSError as exc:
        raise UnsafePipe(f"{folder}: cannot check the pipe folder ({exc.strerror})") from None
    if not stat.S_ISDIR(st.st_mode):
        raise UnsafePipe(f"{folder}: pipe folder is not a directory")
    problem = _owner_problem(st)
    if problem:
        raise UnsafePipe(f"{folder}: unsafe pipe folder: {problem}")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise UnsafePipe(
            f"{folder}: unsafe pipe folder: mode {_mode(st)} is writable by group or others and not sticky "
            f"(another user could replace the pipes); use a private folder or chmod go-w it"
        )
    return st


def _pipe_problem(st: os.stat_result) -> str | None:
    if not stat.S_ISFIFO(st.st_mode):
        for test, kind in ((stat.S_ISLNK, "a symlink"), (stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a folder")):
            if test(st.st_mode):
                return f"is {kind}, not a named pipe (FIFO)"
        return "is not a named pipe (FIFO)"
    problem = _owner_problem(st)
    if problem:
        return problem
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"mode {_mode(st)} is writable by group or others (chmod 600 it, or remove it and let us create it)"
    return None


def verify_pipe(path: str | Path) -> os.stat_result:
    """lstat ``path`` (no symlink is followed) and refuse anything but our own private FIFO."""
    path = Path(path)
    verify_folder(path.parent)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise UnsafePipe(f"{path}: pipe does not exist") from None
    except OSError as exc:
        raise UnsafePipe(f"{path}: cannot check the pipe ({exc.strerror})") from None
    problem = _pipe_problem(st)
    if problem:
        raise UnsafePipe(f"{path}: unsafe pipe: {problem}")
    return st


def _open_verified(path: Path, flags: int) -> int:
    """Open a verified pipe without following symlinks and re-check the descriptor."""
    before = verify_pipe(path)
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise UnsafePipe(f"{path}: unsafe pipe: became a symlink between check and open") from None
        if exc.errno == errno.ENXIO:  # a FIFO opened for writing before any reader: the caller retries
            raise
        raise MPAError(f"{path}: cannot open the pipe ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        problem = _pipe_problem(st)
        if not problem and (st.st_ino, st.st_dev) != (before.st_ino, before.st_dev):
            problem = "was replaced between check and open"
        if problem:
            raise UnsafePipe(f"{path}: unsafe pipe: {problem}")
    except BaseException:
        os.close(fd)
        raise
    return fd


def make_pipes(folder: str | Path) -> tuple[Path, Path]:
    """Create (mode 0600) or verify ``obs_pipe`` / ``plan_pipe`` in a private ``folder``."""
    folder = Path(folder)
    if not folder.exists() and not folder.is_symlink():
        try:
            folder.mkdir(parents=True)
        except OSError as exc:
            raise MPAError(f"{folder}: cannot create the pipe folder ({exc.strerror})") from None
        os.chmod(folder, 0o700)  # ours and private, whatever the umask
    verify_folder(folder)
    out = []
    for name in (OBS_PIPE, PLAN_PIPE):
        p = folder / name
        try:
            os.mkfifo(p, 0o600)
        except FileExistsError:
            pass  # pre-existing (HUGSIM's closed_loop.py makes them too): verified below
        except OSError as exc:
            raise MPAError(f"{p}: cannot create the pipe ({exc.strerror})") from None
        else:
            # mkfifo's mode is narrowed by the umask (never widened); set exactly 0600. The folder
            # was verified above (ours, not writable by others or sticky), so no one can swap p.
            os.chmod(p, 0o600)
        verify_pipe(p)
        out.append(p)
    return out[0], out[1]


def _check_limit(max_bytes: int) -> int:
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
        raise MPAError(f"max_bytes must be a positive integer, got {max_bytes!r}")
    return max_bytes


def send(path: Path, message, timeout: float, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
    """Open the FIFO for writing (waiting for a reader up to ``timeout``), write one pickle."""
    path = Path(path)
    data = pickle.dumps(message, protocol=4)
    if len(data) > _check_limit(max_bytes):
        raise MessageTooLarge(f"{path}: message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    deadline = time.monotonic() + timeout
    while True:
        try:
            fd = _open_verified(path, os.O_WRONLY)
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


def receive(path: Path, timeout: float, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
    """Open the FIFO for reading and read one whole message (until the writer closes).

    At most ``max_bytes`` are accepted; one more byte ends the read with ``MessageTooLarge``."""
    from mpa.records.hugsim_format import restricted_loads  # the allow-list shared with data.pkl

    path = Path(path)
    _check_limit(max_bytes)
    fd = _open_verified(path, os.O_RDONLY)
    chunks, size, deadline, got_writer = [], 0, time.monotonic() + timeout, False
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PipeTimeout(f"{path}: no complete message within {timeout:.1f} s")
            ready, _, _ = select.select([fd], [], [], min(left, 0.05))
            if not ready:
                continue
            chunk = os.read(fd, min(_CHUNK, max_bytes - size + 1))
            if chunk:
                size += len(chunk)
                if size > max_bytes:
                    raise MessageTooLarge(
                        f"{path}: message exceeds the limit of {max_bytes} bytes "
                        f"({max_bytes / (1 << 20):.3g} MiB; raise it with --max-message-mb)"
                    )
                chunks.append(chunk)
                got_writer = True
            elif got_writer:
                break  # EOF after data: the writer closed, the message is complete
            else:
                time.sleep(0.005)  # EOF before any writer opened: keep waiting
    finally:
        os.close(fd)
    try:
        return restricted_loads(b"".join(chunks))  # HUGSIM's protocol (see the module docstring)
    except pickle.UnpicklingError as exc:
        if "refusing" in str(exc):
            raise UnsafePipe(f"{path}: message refused ({exc})") from exc
        raise PeerClosed(f"{path}: incomplete or invalid message ({exc})") from exc
    except Exception as exc:
        raise PeerClosed(f"{path}: incomplete or invalid message ({exc})") from exc


def ego_plan_to_hugsim(plan: np.ndarray) -> np.ndarray:
    """Our ego frame (x forward, y left) -> HUGSIM's planner frame (x right, y forward)."""
    plan = np.asarray(plan, float)
    return np.stack([-plan[..., 1], plan[..., 0]], -1)


def hugsim_plan_to_ego(plan: np.ndarray) -> np.ndarray:
    plan = np.asarray(plan, float)
    return np.stack([plan[..., 1], -plan[..., 0]], -1)
