"""One writer per store: a lease object beside the store, with owner, heartbeat and expiry.

A run that writes a store (``generate``, ``solve-local``) first takes the lease
``<store URL>.lease``: a small JSON object naming the owner (user, host, pid, a random
token), when it was taken, its last heartbeat and when it expires.  While the run
lives, a thread renews it (every ``ttl / 4``); at the end the run deletes it.  A second
run refuses with :class:`StoreBusy`, naming the owner; a lease whose owner died stops
being renewed and is taken over once it expires, or at once when the owner was a
process of this host that no longer exists.

The lease sits beside the store rather than inside it: it must exist before the store's
template does (two runs creating one store at once), and zarr creates a store only in
an empty directory.  Taking it is an exclusive create: ``O_EXCL`` (a hard link of a
complete file) on local disk, a conditional put (``If-None-Match: *``, s3fs's
``mode="create"``) on S3.  Taking over an expired lease is atomic on local disk (a
rename only one process wins, checked against the expired owner's token); on object
stores it is a delete and an exclusive create, so two takers racing after an expiry
both see the create of only one of them succeed.

A writer that is paused past its expiry (SIGSTOP, swapped out, cut off from the network)
may wake up after another run took the lease over.  So every write is fenced
(:class:`Fence`): before a chunk's data and again before its status mark, the writer
reads the lease and stops with :class:`LeaseLost` unless the lease still names its own
owner token and has not expired; the heartbeat does the same check.  What is left is
the time between that read and the region write it guards (on S3 a put per variable,
much of a chunk's time): a writer frozen there finishes that one write when woken, the
data or the status mark of the chunk in flight, never a second chunk; a chunk's data
is a pure function of (seed, scenario id), so it writes the bytes the new owner writes.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import getpass
import json
import os
import socket
import sys
import threading
import time
import uuid

import fsspec
from fsspec.implementations.local import LocalFileSystem

from storage.store import StoreError, normalize_url, with_timeouts

#: Environment variable: seconds a lease stays valid without a heartbeat (default 60).
LEASE_TTL_ENV = "MPC_FACTORY_LEASE_TTL"
DEFAULT_TTL = 60.0


class StoreBusy(StoreError):
    """Another run holds the store's lease."""


class LeaseLost(StoreBusy):
    """This run's lease expired or was taken over: it must not write again."""


def command_line(argv: list[str] | None = None) -> str:
    """What the lease records as the owner's command: the program's name and arguments
    (a flow run started by Prefect names its flow run instead of Prefect's engine.py)."""
    argv = sys.argv if argv is None else argv
    return " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(argv))[:200]


def lease_url(url: str) -> str:
    return normalize_url(url).rstrip("/") + ".lease"


def _default_ttl() -> float:
    raw = os.environ.get(LEASE_TTL_ENV)
    if not raw:
        return DEFAULT_TTL
    try:
        ttl = float(raw)
    except ValueError:
        raise ValueError(f"{LEASE_TTL_ENV}: must be a number of seconds, got {raw!r}") from None
    if not 1.0 <= ttl <= 86400.0:
        raise ValueError(f"{LEASE_TTL_ENV}: must be in [1, 86400] seconds, got {raw!r}")
    return ttl


def _iso(seconds: float) -> str:
    return dt.datetime.fromtimestamp(seconds, dt.UTC).isoformat(timespec="seconds")


def describe(record: dict) -> str:
    """Who holds a lease, for a message."""
    expires_in = record.get("expires", 0) - time.time()
    return (
        f"{record.get('user', '?')}@{record.get('host', '?')} pid {record.get('pid', '?')} "
        f"(`{record.get('command', '?')}`, since {record.get('acquired_at', '?')}, last heartbeat "
        f"{record.get('heartbeat_at', '?')}, expires in {max(expires_in, 0):.0f} s)"
    )


def _owner_died(record: dict) -> bool:
    """The lease was taken on this host by a process that no longer exists (a SIGKILLed
    run): no need to wait for its expiry.  Elsewhere only the expiry can tell."""
    if record.get("host") != socket.gethostname() or not isinstance(record.get("pid"), int):
        return False
    try:
        os.kill(record["pid"], 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def _lost_message(url: str, path_url: str, current: dict | None, what: str) -> str:
    if current is None:
        holder = "the lease is gone (taken over by another run, which may have finished)"
    elif current.get("expires", 0) < time.time() and current.get("owner") != "unknown":
        holder = "the lease has expired"
    else:
        holder = f"it is now held by {describe(current)}"
    return (
        f"store: {url}: this run lost its lease ({path_url}): its heartbeat stalled past the "
        f"expiry (a paused, swapped-out or disconnected process) and {holder}; this run stopped "
        f"before {what}, so every chunk in the store has one writer. Let the other run finish, "
        "or run the same command again once it has."
    )


#: Every lease this process holds, by owner token (for :func:`release_all`).
_held: dict[str, StoreLease] = {}
#: Leases a command took before it started Prefect, offered to the flow it runs, by URL.
_offered: dict[str, StoreLease] = {}


def release_all() -> None:
    """Give back every lease this process holds (a command stopping at once)."""
    for lease in list(_held.values()):
        try:
            lease.release()
        except Exception:  # noqa: BLE001 - the others still go
            pass


@contextlib.contextmanager
def offered(lease: StoreLease):
    """Within this block a flow run in this process on ``lease``'s store uses ``lease``
    (:func:`held`) instead of asking for its own, which it would be refused."""
    _offered[lease.url] = lease
    try:
        yield lease
    finally:
        _offered.pop(lease.url, None)


def held(url: str) -> StoreLease | None:
    """The lease offered to flow runs of this process on ``url``, if any."""
    lease = _offered.get(normalize_url(url))
    return lease if lease is not None and lease.held else None


class Fence:
    """What a writer checks before each write: the lease still names ``token`` and has not
    expired.  Small and picklable, so it travels with a chunk to a Dask worker."""

    def __init__(self, url: str, storage_options: dict | None, token: str):
        self.url, self.storage_options, self.token = normalize_url(url), storage_options, token

    def __reduce__(self):
        return (Fence, (self.url, self.storage_options, self.token))

    def check(self, what: str = "its next write") -> None:
        """Raise :class:`LeaseLost` unless the lease is still ours and unexpired."""
        probe = StoreLease(self.url, self.storage_options, ttl=DEFAULT_TTL)
        current = probe.read()
        if current is None or current.get("owner") != self.token or current.get("expires", 0) < time.time():
            raise LeaseLost(_lost_message(self.url, probe.path_url, current, what))


class StoreLease:
    """The lease on one store; use as a context manager, or :meth:`acquire` / :meth:`release`."""

    def __init__(
        self,
        url: str,
        storage_options: dict | None = None,
        ttl: float | None = None,
        run: str | None = None,
        command: str | None = None,
    ):
        self.url = normalize_url(url)
        # The orchestrator's id of the run writing (a Prefect flow run): a run that takes
        # over this lease after a crash learns which run it resumes (``previous``).
        self.run = run
        self.previous: dict | None = None
        self.path_url = lease_url(url)
        self.storage_options = storage_options
        self.ttl = _default_ttl() if ttl is None else float(ttl)
        self.command = command
        options = with_timeouts(self.url, storage_options) or {}
        self.fs, self.path = fsspec.core.url_to_fs(self.path_url, **options)
        self.local = isinstance(self.fs, LocalFileSystem)
        self.token = uuid.uuid4().hex
        self.held = False
        self.lost = False  # the heartbeat found the lease gone, expired or taken over
        self.lost_to: dict | None = None  # the lease the heartbeat found instead of ours
        self.generation = 1  # one more than the lease this one took over
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._acquired = 0.0

    # -- the record -------------------------------------------------------------------

    def _record(self, now: float) -> dict:
        return {
            "owner": self.token,
            "store": self.url,
            "user": getpass.getuser(),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "command": self.command or command_line(),
            "generation": self.generation,
            "acquired": self._acquired,
            "acquired_at": _iso(self._acquired),
            "heartbeat": now,
            "heartbeat_at": _iso(now),
            "expires": now + self.ttl,
            "ttl": self.ttl,
            "run": self.run,
        }

    def read(self) -> dict | None:
        """The lease as stored, None when there is none; an unreadable one counts as held
        until it is older than the ttl (a writer may be half-way)."""
        try:
            raw = self.fs.cat_file(self.path)
        except FileNotFoundError:
            return None
        try:
            record = json.loads(raw)
            if isinstance(record, dict) and "owner" in record:
                return record
        except (UnicodeDecodeError, json.JSONDecodeError):
            pass
        try:
            modified = self.fs.modified(self.path).timestamp()
        except (FileNotFoundError, NotImplementedError):
            modified = time.time()
        return {
            "owner": "unknown",
            "user": "?",
            "host": "?",
            "pid": "?",
            "command": "unreadable lease",
            "expires": modified + self.ttl,
        }

    def _create(self, record: dict) -> bool:
        """Exclusive create; False if a lease exists."""
        data = json.dumps(record, indent=1).encode()
        if self.local:
            os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
            temporary = f"{self.path}.{self.token}.tmp"
            with open(temporary, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            try:
                os.link(temporary, self.path)  # atomic, and fails if the lease exists
                return True
            except FileExistsError:
                return False
            finally:
                os.unlink(temporary)
        try:
            self.fs.pipe_file(self.path, data, mode="create")
            return True
        except FileExistsError:
            return False

    def _remove_expired(self, expired: dict) -> bool:
        """Remove ``expired`` if it is still the lease there; True if it went."""
        if not self.local:
            if (self.read() or {}).get("owner") != expired.get("owner"):
                return False
            self.fs.rm(self.path)
            return True
        aside = f"{self.path}.expired.{self.token}"
        try:
            os.rename(self.path, aside)  # only one process renames a given file
        except FileNotFoundError:
            return False
        try:
            with open(aside, "rb") as handle:
                moved = json.loads(handle.read())
        except (OSError, json.JSONDecodeError):
            moved = {}
        if expired.get("owner") not in ("unknown", moved.get("owner")):
            try:  # a fresh lease of a faster taker: put it back
                os.link(aside, self.path)
            except FileExistsError:
                pass
            os.unlink(aside)
            return False
        os.unlink(aside)
        return True

    # -- taking and giving back -----------------------------------------------------------

    def acquire(self) -> StoreLease:
        now = time.time()
        self._acquired = now
        if not self._create(self._record(now)):
            current = self.read()
            if current is not None and current.get("expires", 0) > time.time() and not _owner_died(current):
                raise StoreBusy(
                    f"store: {self.url} is in use by {describe(current)}; nothing was "
                    f"written. Wait for that run, or stop it; a lease whose owner died is "
                    f"taken over after it expires ({self.path_url})."
                )
            if current is not None:
                generation = current.get("generation")
                self.generation = generation + 1 if isinstance(generation, int) and generation > 0 else 2
            if current is not None and not self._remove_expired(current):
                raise StoreBusy(
                    f"store: {self.url}: another run took over its expired lease "
                    f"just now ({self.path_url}); nothing was written."
                )
            if not self._create(self._record(time.time())):
                current = self.read() or {}
                raise StoreBusy(f"store: {self.url} is in use by {describe(current)}; nothing was written.")
            self.previous = current
        self.held = True
        self.lost, self.lost_to = False, None
        _held[self.token] = self
        self._stop.clear()
        self._thread = threading.Thread(target=self._heartbeat, name=f"lease {self.url}", daemon=True)
        self._thread.start()
        return self

    def renew(self) -> bool:
        """One heartbeat: extend the expiry if the lease is still ours and unexpired."""
        current = self.read()
        if current is None or current.get("owner") != self.token or current.get("expires", 0) < time.time():
            self.lost, self.lost_to = True, current
            return False
        data = json.dumps(self._record(time.time()), indent=1).encode()
        if self.local:
            temporary = f"{self.path}.{self.token}.tmp"
            with open(temporary, "wb") as handle:
                handle.write(data)
            os.replace(temporary, self.path)
        else:
            self.fs.pipe_file(self.path, data)
        return True

    def fence(self) -> Fence:
        """The check a writer makes before each write under this lease."""
        return Fence(self.url, self.storage_options, self.token)

    def check(self, what: str = "its next write") -> None:
        """Raise :class:`LeaseLost` if the heartbeat found the lease lost, or the lease
        read now is not ours or has expired."""
        if self.lost:
            raise LeaseLost(_lost_message(self.url, self.path_url, self.lost_to, what))
        try:
            self.fence().check(what)
        except LeaseLost:
            self.lost = True
            raise

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.ttl / 4):
            try:
                if not self.renew():
                    return
            except OSError:
                continue  # a transient storage error: the next beat tries again

    def release(self) -> None:
        if not self.held:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.held = False
        _held.pop(self.token, None)
        current = self.read()
        if current is not None and current.get("owner") == self.token:
            try:
                self.fs.rm(self.path)
            except FileNotFoundError:
                pass

    def __enter__(self) -> StoreLease:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def refuse_if_held(url: str, storage_options: dict | None = None) -> None:
    """Raise :class:`StoreBusy` if a live lease is on ``url`` (a check before reading a
    store that a run may be writing; the run itself takes the lease, which is what
    guarantees one writer)."""
    probe = StoreLease(url, storage_options, ttl=DEFAULT_TTL)
    current = probe.read()
    if current is not None and current.get("expires", 0) > time.time() and not _owner_died(current):
        raise StoreBusy(
            f"store: {probe.url} is in use by {describe(current)}; nothing was written. "
            "Wait for that run, or stop it; a lease whose owner died is taken over "
            f"after it expires ({probe.path_url})."
        )
