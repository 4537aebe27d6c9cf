"""Temporary sibling folders for atomic writes, and the cleanup of those a killed process left.

A dataset (data/write.py) or an exported policy (export.py) is written into a hidden sibling
folder `.<name>.tmp-<host>-<pid>-<random>` and renamed into place when complete, so a reader
never sees half of it. A `kill -9` leaves that folder behind; the next writer of the same name
removes the ones whose process is gone (same host only: on a shared filesystem another host's
pid means nothing here), so a rerun starts clean instead of piling up partial copies.

Replacing a folder (`--overwrite`) goes through `check_replace` (before any work: refuses a
folder this project did not write, so a user's files are never deleted) and `swap_in` (the one
folder swap: old folder aside, new one renamed in, old one removed). A writer says which folders
are its own with a predicate or the marker file it leaves (`write_marker`, MARKER).
`new_folder(final, owned)` is the whole pattern (stale siblings removed, a fresh temporary folder
yielded, swapped in when the block ends, removed when it raises): export.py, weights/checkpoint.py
and weights/export_hf.py write through it. One file: `write_file(path, fn)`, `write_json_atomic`.

This module must not know what is inside the folders beyond the marker a writer names.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import tempfile
import uuid
from typing import Callable, Optional

_HOST = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:32] or "host"


def tmp_sibling(final_path: str, tag: str = "") -> str:
    """A fresh temporary path beside `final_path` (not created), owned by this process."""
    parent, base = os.path.split(os.path.abspath(final_path))
    return os.path.join(parent, f".{base}{tag}.tmp-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale(final_path: str, tag: str = "") -> list[str]:
    """Remove temporary siblings of `final_path` left by dead processes of this host; returns them."""
    parent, base = os.path.split(os.path.abspath(final_path))
    if not os.path.isdir(parent):
        return []
    pattern = re.compile(rf"^\.{re.escape(base + tag)}\.tmp-{re.escape(_HOST)}-(\d+)-[0-9a-f]{{8}}(\.old)?$")
    removed = []
    for name in os.listdir(parent):
        m = pattern.match(name)
        if m and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
            shutil.rmtree(os.path.join(parent, name), ignore_errors=True)
            removed.append(name)
    return removed


# ----------------------------------------------------------------------------- replacing a folder

MARKER = ".evla_jax_written"  # left by a writer in each folder it writes: the folder is its own


def write_marker(folder: str, writer: str) -> None:
    """Mark `folder` as written by `writer` (a module name), so a later --overwrite may replace it."""
    with open(os.path.join(folder, MARKER), "w") as f:
        json.dump({"writer": writer}, f)


def has_marker(folder: str) -> bool:
    return os.path.isfile(os.path.join(folder, MARKER))


def _listing(folder: str) -> tuple[int, list[str]]:
    names = []
    for d, _, files in os.walk(folder):
        names += [os.path.relpath(os.path.join(d, f), folder) for f in files]
    return len(names), sorted(names)[:3]


def _a(what: str) -> str:
    return f"{'an' if what[:1].lower() in 'aeiou' else 'a'} {what}"


def check_replace(final: str, overwrite: bool, owned: Callable[[str], bool] = has_marker, *,
                  what: str = "folder", flag: str = "--out") -> None:
    """Before any work: refuse to write over `final` unless it is absent, or `overwrite` is set
    and `final` is a folder this project wrote (`owned(final)`) or an empty one. Raises
    FileExistsError naming the folder and the fix; deletes nothing."""
    final = os.path.abspath(final)
    if not os.path.lexists(final):
        return
    if not overwrite:
        raise FileExistsError(f"{flag}={final} exists already: pass --overwrite to replace it, or another {flag}")
    if os.path.islink(final) or not os.path.isdir(final):
        raise FileExistsError(f"{flag}={final} is a file or a link, not {_a(what)} that evla_jax wrote: "
                              f"--overwrite will not delete it; pass another {flag}")
    if owned(final):
        return
    n, first = _listing(final)
    if n == 0 and not os.listdir(final):
        return
    raise FileExistsError(f"{flag}={final} is not {_a(what)} that evla_jax wrote (it holds {n} files, e.g. "
                          f"{first}): --overwrite replaces only evla_jax's own output, nothing was "
                          f"deleted; pass another {flag}, or move that folder away yourself")


def swap_in(tmp: str, final: str, owned: Optional[Callable[[str], bool]] = None, *,
            what: str = "folder", flag: str = "--out") -> str:
    """Rename the complete folder `tmp` to `final`; an existing `final` (checked again with
    check_replace's rule when `owned` is given: it may have appeared while writing) is renamed
    aside first and removed after, so `final` is always one whole folder. Returns `final`."""
    final = os.path.abspath(final)
    if os.path.lexists(final):
        if owned is not None:
            check_replace(final, True, owned, what=what, flag=flag)
        old = f"{tmp}.old"
        os.rename(final, old)
        try:
            os.rename(tmp, final)
        except BaseException:
            os.rename(old, final)  # put the old one back: nothing lost
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)
    return final


@contextlib.contextmanager
def new_folder(final: str, owned: Optional[Callable[[str], bool]] = None, *, what: str = "folder",
               flag: str = "--out"):
    """`with new_folder(out) as tmp:` write the folder's files into `tmp`; when the block ends it
    becomes `final` in one swap (swap_in, with `owned` checked again); when the block raises, `tmp`
    is removed and `final` is left as it was. Folders a killed writer of `final` left are removed
    first. (check_replace before any work is the caller's: it knows the flag to name.)"""
    final = os.path.abspath(final)
    os.makedirs(os.path.dirname(final), exist_ok=True)
    remove_stale(final)
    tmp = tmp_sibling(final)
    os.makedirs(tmp)
    try:
        yield tmp
        swap_in(tmp, final, owned, what=what, flag=flag)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_json_atomic(path: str, obj) -> None:
    """`obj` as JSON (indent 2, a final newline) at `path`, whole or not at all: written to
    `<path>.tmp-<pid>`, then renamed (a writer killed mid-write leaves only that file, which
    checkpoints._remove_stale_json_tmp recognizes by its pid)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_file(path: str, write: Callable[[str], None]) -> str:
    """One file written atomically: `write(tmp)` fills a temporary file in the same folder (made
    if missing), which is renamed to `path` when it returns (mode 0644); removed if it raises."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
