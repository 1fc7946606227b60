"""Credentials of the zenoh bus: files of `user:password` lines (zenoh's own `dictionary_file` format),
private to this user, and `gcs keys init DIR` that makes them.

    DIR/zenoh-users      every user of the mission's bus: `gcs` (the supervisor) and `agent-<id>` per
                         agent; the supervisor's file (`[network] credentials`), its router's dictionary
    DIR/agent-<id>.cred  agent <id>'s own line only: what `gcs agent --id <id> --credentials` reads on the
                         machine that runs that controller

Every file is created with mode 0600 (DIR with 0700) and never overwritten; a file that is not a regular
file of this user, or that group or others may read or write, is refused (`CredentialsError`, a
MissionError: exit 2) before anything starts. Passwords are 32 random URL-safe characters
(`secrets.token_urlsafe`); they go to zenoh's config in memory only, never to a log or a command line.

`RunCredentials` is what a run uses: the mission's file, or throw-away credentials made for this run
in a private temporary directory when the mission names none (removed as soon as the router has read
them: zenoh reads its users file once, when it opens).
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from gcs.mission import MissionError
from protocol.files import private_file_problem
from protocol.zenoh_config import SUPERVISOR_USER, UserPassword, agent_user

__all__ = ["AGENTS_FILE", "USERS_FILE", "CredentialsError", "RunCredentials", "agent_file", "check_private",
           "init_keys", "login_for", "read_credentials", "run_credentials", "write_credentials"]

USERS_FILE = "zenoh-users"
AGENTS_FILE = "zenoh-credentials"  # a run's throw-away agents' credentials, in its log directory
_USER = re.compile(r"^[A-Za-z0-9_.\-]+$")
_PASSWORD = re.compile(r"^[!-~]+$")  # printable ASCII, no spaces
MAX_FILE = 1 << 20


class CredentialsError(MissionError):
    """A credentials file that cannot be used; the message names it and says why."""


def agent_file(agent_id: int | str) -> str:
    return f"{agent_user(agent_id)}.cred"


def check_private(path: str | Path, what: str = "credentials file") -> os.stat_result:
    """The file's stat if it is a regular file of this user that neither group nor others may access."""
    st, why = private_file_problem(path)
    if why is not None or st is None:
        hint = " (make one with `gcs keys init DIR`)" if st is None and why == "no such file" else ""
        raise CredentialsError(f"{what} {str(path)!r}: {why}{hint}")
    return st


def read_credentials(path: str | Path, what: str = "credentials file") -> dict[str, str]:
    """{user: password} of a private `user:password` file (one per line; blank lines are not allowed, as
    zenoh's own reader does not allow them)."""
    st = check_private(path, what)
    if st.st_size > MAX_FILE:
        raise CredentialsError(f"{what} {str(path)!r}: {st.st_size} bytes, not a credentials file")
    try:
        text = Path(path).read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise CredentialsError(f"{what} {str(path)!r}: cannot read it ({exc})") from None
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        user, sep, password = line.partition(":")
        if not sep or not _USER.match(user) or not _PASSWORD.match(password):
            raise CredentialsError(f"{what} {str(path)!r}, line {n}: expected user:password (user of "
                                   "[A-Za-z0-9_.-], password of printable characters without spaces)")
        if user in users:
            raise CredentialsError(f"{what} {str(path)!r}, line {n}: user {user!r} twice")
        users[user] = password
    if not users:
        raise CredentialsError(f"{what} {str(path)!r}: no user:password line")
    return users


def write_credentials(path: str | Path, users: dict[str, str]) -> Path:
    """Create `path` (mode 0600, never over an existing file) with the users' lines."""
    p = Path(path)
    body = "".join(f"{u}:{pw}\n" for u, pw in users.items())
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except FileExistsError:
        raise CredentialsError(f"{str(p)!r} exists: not overwritten (remove it first to make new credentials)") \
            from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, body.encode("ascii"))
    finally:
        os.close(fd)
    return p


def new_users(agent_ids: Iterable[int | str]) -> dict[str, str]:
    """Fresh passwords for the supervisor and every agent."""
    users = {SUPERVISOR_USER: secrets.token_urlsafe(24)}
    for i in agent_ids:
        users[agent_user(i)] = secrets.token_urlsafe(24)
    return users


def make_private_dirs(d: Path) -> None:
    """d and every missing folder above it, made mode 0700 whatever the umask (under umask 000 a plain
    mkdir leaves the parents it makes 0777: anyone could swap the keys' folder)."""
    missing = []
    p = d
    while not p.exists() and not p.is_symlink() and p != p.parent:
        missing.append(p)
        p = p.parent
    for folder in reversed(missing):
        try:
            folder.mkdir(mode=0o700)
        except FileExistsError:  # made meanwhile by someone else: its mode is checked (d) or theirs
            continue
        os.chmod(folder, 0o700)


def init_keys(directory: str | Path, agent_ids: Iterable[int | str]) -> list[Path]:
    """`gcs keys init DIR`: DIR/zenoh-users (every user) and DIR/agent-<id>.cred per agent. Refuses to
    overwrite any of them (nothing is written then)."""
    ids = list(dict.fromkeys(str(i) for i in agent_ids))
    if not ids:
        raise CredentialsError("gcs keys init: no agent ids")
    d = Path(directory)
    make_private_dirs(d)
    if d.stat().st_mode & 0o077:
        raise CredentialsError(f"{str(d)!r}: group or others may access this directory; run `chmod 700 {d}` "
                               "or choose another")
    users = new_users(ids)
    targets = [(d / USERS_FILE, users)] + [(d / agent_file(i), {agent_user(i): users[agent_user(i)]}) for i in ids]
    existing = [str(p) for p, _ in targets if p.exists() or p.is_symlink()]
    if existing:
        raise CredentialsError(f"{', '.join(existing)}: exist(s), not overwritten (remove them first)")
    return [write_credentials(p, u) for p, u in targets]


def login_for(path: str | Path, user: str, what: str = "credentials file") -> UserPassword:
    """The login of `user` from a credentials file (its own file, or a file of every user)."""
    users = read_credentials(path, what)
    if user not in users:
        raise CredentialsError(f"{what} {str(path)!r}: no credentials for user {user!r} "
                               f"(users in it: {', '.join(sorted(users))})")
    return UserPassword(user, users[user])


class RunCredentials:
    """The bus credentials of one run: `users_file` is the router's dictionary (the mission's
    `[network] credentials`, checked, or throw-away ones in a private temporary directory)."""

    def __init__(self, users_file: Path, users: dict[str, str], tmpdir: Path | None = None):
        self.users_file, self.users, self._tmpdir = users_file, users, tmpdir
        self.written: list[Path] = []

    @property
    def throwaway(self) -> bool:
        return self._tmpdir is not None

    @classmethod
    def from_file(cls, path: str | Path, what: str = "network.credentials") -> RunCredentials:
        return cls(Path(path), read_credentials(path, what))

    @classmethod
    def make_throwaway(cls, agent_ids: Iterable[int | str]) -> RunCredentials:
        users = new_users(agent_ids)
        tmp = Path(tempfile.mkdtemp(prefix="gcs-zenoh-"))  # mode 0700
        try:
            return cls(write_credentials(tmp / USERS_FILE, users), users, tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def router_opened(self) -> None:
        """zenoh read the users file when the router opened: throw-away ones need not stay on disk (so
        that not even a killed run leaves them behind)."""
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def missing(self, agent_ids: Iterable[int | str]) -> list[str]:
        return [agent_user(i) for i in agent_ids if agent_user(i) not in self.users]

    def write_agents_file(self, path: Path, agent_ids: Iterable[int | str]) -> Path:
        """The agents' lines (not the supervisor's) in `path`, mode 0600: for `gcs agent --credentials`. A
        file left there by an earlier run that could not clean up (killed) is replaced."""
        if path.is_symlink() or path.is_file():
            path.unlink()
        out = write_credentials(path, {agent_user(i): self.users[agent_user(i)] for i in agent_ids})
        self.written.append(out)
        return out

    def close(self) -> None:
        """Remove what was made for this run (throw-away credentials are worthless after it)."""
        for p in self.written:
            try:
                p.unlink()
            except OSError:
                pass
        self.written = []
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None


def run_credentials(settings, agent_ids: Iterable[int | str], *, external_agents: bool = False
                    ) -> RunCredentials | None:
    """The mission's `[network] credentials`, checked (and its TLS private key's permissions), before
    anything starts; None when it names none (the run then makes throw-away credentials). With external
    agents every agent must have a user in the file."""
    key = getattr(settings, "tls_private_key", "")
    if key:
        check_private(key, "network.tls_private_key")
    path = getattr(settings, "credentials", "")
    if not path:
        return None
    creds = RunCredentials.from_file(path)
    missing = creds.missing(agent_ids)
    if external_agents and missing:
        raise CredentialsError(f"network.credentials {path!r}: no user {', '.join(missing)} (their controllers "
                               "could never log in); make the file with `gcs keys init DIR --agents ...`")
    return creds
