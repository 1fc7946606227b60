"""Secret files (MAVLink signing keys, zenoh credentials): one rule for what may hold a secret."""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["private_file_problem"]


def private_file_problem(path: str | Path) -> tuple[os.stat_result | None, str | None]:
    """(stat, None) if `path` is a regular file of this user that neither group nor others may access;
    else (stat or None, why), `why` ending with the command that fixes it where there is one."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        return None, "no such file"
    except OSError as exc:
        return None, f"cannot read it: {exc.strerror or exc}"
    if not stat.S_ISREG(st.st_mode):
        return st, "not a regular file"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return st, f"owned by user {st.st_uid}, not by this user ({os.getuid()})"
    if st.st_mode & 0o077:
        return st, f"group or others may access it (mode {stat.S_IMODE(st.st_mode):04o}); run `chmod 600 {p}`"
    return st, None
