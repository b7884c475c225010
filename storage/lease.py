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
"""

from __future__ import annotations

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


class StoreLease:
    """The lease on one store; use as a context manager, or :meth:`acquire` / :meth:`release`."""

    def __init__(self, url: str, storage_options: dict | None = None, ttl: float | None = None, run: str | None = None):
        self.url = normalize_url(url)
        # The orchestrator's id of the run writing (a Prefect flow run): a run that takes
        # over this lease after a crash learns which run it resumes (``previous``).
        self.run = run
        self.previous: dict | None = None
        self.path_url = lease_url(url)
        self.ttl = _default_ttl() if ttl is None else float(ttl)
        options = with_timeouts(self.url, storage_options) or {}
        self.fs, self.path = fsspec.core.url_to_fs(self.path_url, **options)
        self.local = isinstance(self.fs, LocalFileSystem)
        self.token = uuid.uuid4().hex
        self.held = False
        self.lost = False  # the heartbeat found the lease gone or taken over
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
            "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:200],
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
        self._stop.clear()
        self._thread = threading.Thread(target=self._heartbeat, name=f"lease {self.url}", daemon=True)
        self._thread.start()
        return self

    def renew(self) -> bool:
        """One heartbeat: extend the expiry if the lease is still ours and unexpired."""
        current = self.read()
        if current is None or current.get("owner") != self.token or current.get("expires", 0) < time.time():
            self.lost = True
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
    """Raise :class:`StoreBusy` if a live lease is on ``url`` (a check before starting a
    run; the run itself takes the lease, which is what guarantees one writer)."""
    probe = StoreLease(url, storage_options, ttl=DEFAULT_TTL)
    current = probe.read()
    if current is not None and current.get("expires", 0) > time.time() and not _owner_died(current):
        raise StoreBusy(
            f"store: {probe.url} is in use by {describe(current)}; nothing was written. "
            "Wait for that run, or stop it; a lease whose owner died is taken over "
            f"after it expires ({probe.path_url})."
        )
