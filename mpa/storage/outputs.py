"""Output folders a command owns, and folders replaced only when they are ours.

The rule every writing command follows: it only ever replaces what it wrote itself.

- :func:`claim_output` makes a folder a command's output: an absent or empty folder is taken
  (a marker file ``.mpa-output.json`` records which command owns it); a folder with our marker of
  the same kind (or, for outputs made before the marker existed, the kind's own format file) is
  resumed; anything else is refused before any work is done.
- :func:`staged_folder` builds a folder in a fresh temp folder beside its final place and moves it
  there in one rename; an existing final folder is replaced only when it is of our format and
  holds nothing but our files. A failure removes the temp folder (and only it).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from mpa.errors import FormatError, InputError
from mpa.storage.atomic import write_text
from mpa.storage.jsonfile import read_json

MARKER = ".mpa-output.json"


def _check_writable(folder: Path) -> None:
    """Probe by creating (and removing) a temp file: permissions, read-only file systems and
    quotas all show, before any work is done."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".mpa-probe-", dir=folder)
    except OSError as exc:
        raise InputError(f"{folder}: output folder is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)


def _marker_kind(folder: Path) -> str | None:
    path = folder / MARKER
    if not path.is_file():
        return None
    data = read_json(path, "output marker", max_bytes=1 << 16)
    if not isinstance(data, dict) or not isinstance(data.get("kind"), str):
        raise FormatError(path, "kind", "damaged output marker: expected an object with a string 'kind'")
    return data["kind"]


def owned_by(folder: str | os.PathLike, kind: str) -> bool:
    """``folder`` carries the output marker of the command ``kind`` (a damaged marker: no)."""
    try:
        return _marker_kind(Path(folder)) == kind
    except FormatError:
        return False


def write_marker(folder: str | os.PathLike, kind: str) -> None:
    """Mark ``folder`` as the output of the command ``kind``."""
    write_text(Path(folder) / MARKER, json.dumps({"kind": kind}))


def claim_output(folder: str | os.PathLike, kind: str, legacy: tuple[str, ...] = ()) -> Path:
    """Take ``folder`` as the output of the command ``kind`` (e.g. ``"mpa eval"``) or refuse.

    ``legacy``: files whose presence marks an output of this kind written before markers
    existed (their own format is checked by the command's reader on resume)."""
    folder = Path(folder)
    if folder.is_symlink() and not folder.exists():
        raise InputError(f"{folder}: output folder is a dangling symbolic link")
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: --out must be a folder, but it is a file")
    if not folder.exists():
        parent = next((p for p in folder.parents if p.exists()), Path("."))
        if not parent.is_dir():
            raise InputError(f"{folder}: cannot create the output folder ({parent} is a file)")
        try:
            _check_writable(parent)
        except InputError as exc:
            raise InputError(f"{folder}: cannot create the output folder ({exc})") from None
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from None
    else:
        _check_writable(folder)
        owner = _marker_kind(folder)
        if owner is not None:
            if owner != kind:
                raise InputError(
                    f"{folder}: this folder is the output of `{owner}`, not of `{kind}`; choose another --out"
                )
            return folder
        entries = [p.name for p in folder.iterdir()]
        if entries and not any((folder / name).exists() for name in legacy):
            shown = ", ".join(sorted(entries)[:5]) + (" ..." if len(entries) > 5 else "")
            raise InputError(
                f"{folder}: the folder exists and holds files that `{kind}` did not write ({shown}); "
                "refusing to write into it: choose a new or empty --out"
            )
    write_marker(folder, kind)
    return folder


def foreign_files(folder: Path, ours: Callable[[str], bool]) -> list[str]:
    """Paths (relative, '/'-separated) of the files under ``folder`` that ``ours`` rejects."""
    out = []
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        for name in files + [d for d in dirs if Path(root, d).is_symlink()]:
            r = (rel / name).as_posix()
            if not ours(r):
                out.append(r)
    return sorted(out)


def check_replaceable(final: Path, is_ours: Callable[[Path], bool], ours: Callable[[str], bool], what: str) -> None:
    """Raise unless ``final`` is absent, or a folder of our format holding only our files."""
    if not (final.exists() or final.is_symlink()):
        return
    if final.is_symlink() or not final.is_dir():
        raise InputError(f"{final} exists and is not {what}; refusing to replace it")
    if not any(final.iterdir()):
        return
    if not is_ours(final):
        raise InputError(
            f"{final} exists and is not {what}; refusing to replace it (choose another folder or remove it yourself)"
        )
    foreign = foreign_files(final, ours)
    if foreign:
        shown = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "")
        raise InputError(f"{final} holds files that are not part of {what} ({shown}); refusing to replace it")


@contextlib.contextmanager
def staged_folder(
    final: str | os.PathLike,
    is_ours: Callable[[Path], bool],
    ours: Callable[[str], bool] = lambda rel: True,
    what: str = "an output of this command",
) -> Iterator[Path]:
    """Yield a new temp folder beside ``final``; on success it becomes ``final`` in one rename.

    ``is_ours(folder)``: the existing folder carries our format marker; ``ours(relpath)``:
    a file inside it is one our format writes. Checked before the work and again before the
    swap; a refusal or failure leaves ``final`` untouched and removes only the temp folder."""
    final = Path(final)
    check_replaceable(final, is_ours, ours, what)
    final.parent.mkdir(parents=True, exist_ok=True)
    _check_writable(final.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=final.parent))
    try:
        yield tmp
        check_replaceable(final, is_ours, ours, what)
        if final.is_dir():
            trash = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
            os.replace(final, trash)
            os.replace(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)  # only our own files (checked above)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
