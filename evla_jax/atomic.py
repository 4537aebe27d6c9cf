"""Temporary sibling folders for atomic writes, and the cleanup of those a killed process left.

A dataset (data/write.py) or an exported policy (export.py) is written into a hidden sibling
folder `.<name>.tmp-<host>-<pid>-<random>` and renamed into place when complete, so a reader
never sees half of it. A `kill -9` leaves that folder behind; the next writer of the same name
removes the ones whose process is gone (same host only: on a shared filesystem another host's
pid means nothing here), so a rerun starts clean instead of piling up partial copies.

This module must not know what is inside the folders.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import uuid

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
