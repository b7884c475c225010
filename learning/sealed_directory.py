"""A controller directory read as data: regular files only, each read with a size limit,
every file named in a SHA-256 manifest written at export and checked at load.

A directory is *sealed* by :func:`seal_directory`: ``manifest.json`` lists every other
file under it (relative POSIX paths) with its size and SHA-256, so whatever an exporter
writes (the skops model, ``controller.json``, a compiled library or an ONNX file beside
them) is covered.  :func:`read_sealed_directory` refuses, in one line naming the path:
a symlink, a FIFO, a device or any other non-regular file anywhere under the directory;
a file over its size limit; a file missing from the directory, one the manifest does not
name, or one whose bytes differ.  It returns the bytes it hashed, so what is checked is
exactly what is used (no second read a swap could race).

The manifest is tamper-evident, not a signature: whoever can write the directory can
rewrite it.  What makes a directory safe to load is that nothing in it is code
(:mod:`learning.safe_estimator`, :mod:`learning.controller_schema`); the manifest makes
an accidental or partial change visible, and names it.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

MANIFEST = "manifest.json"
#: Bytes a file may have, by name; any other file gets DEFAULT_LIMIT.
LIMITS = {"controller.json": 1 << 20, MANIFEST: 1 << 20, "model.skops": 256 << 20}
DEFAULT_LIMIT = 256 << 20
#: Entries (files and folders) a controller directory may hold.
MAX_ENTRIES = 64
MAX_DEPTH = 4


class DirectoryRefused(ValueError):
    """A controller directory that is not plain, bounded, sealed data (one line)."""


def limit_of(relative: str) -> int:
    return LIMITS.get(relative, DEFAULT_LIMIT)


def read_bounded(path: Path, limit: int, *, name: str) -> bytes:
    """The bytes of the regular file ``path`` (never followed through a symlink, never
    blocking on a FIFO), refused when it is anything else or longer than ``limit``."""
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise DirectoryRefused(f"{name}: missing") from None
    except OSError as error:  # ELOOP: a symlink; EACCES, ...
        raise DirectoryRefused(f"{name}: cannot be opened as a plain file ({error.strerror})") from None
    with os.fdopen(descriptor, "rb") as handle:
        mode = os.fstat(handle.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise DirectoryRefused(f"{name}: not a regular file (a {_kind(mode)}); refused")
        data = handle.read(limit + 1)
    if len(data) > limit:
        raise DirectoryRefused(f"{name}: larger than its limit of {limit} bytes; refused")
    return data


def _kind(mode: int) -> str:
    for test, kind in ((stat.S_ISDIR, "folder"), (stat.S_ISFIFO, "FIFO"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return kind
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    return "special file"


def listed_files(directory: Path) -> list[str]:
    """Relative POSIX paths of the regular files under ``directory``, refusing a symlink,
    a special file, more than MAX_ENTRIES entries or folders deeper than MAX_DEPTH."""
    found: list[str] = []
    pending = [(directory, 0)]
    entries = 0
    while pending:
        folder, depth = pending.pop()
        with os.scandir(folder) as scan:
            for entry in scan:
                entries += 1
                relative = Path(entry.path).relative_to(directory).as_posix()
                if entries > MAX_ENTRIES:
                    raise DirectoryRefused(f"{directory.name}: more than {MAX_ENTRIES} entries; refused")
                mode = entry.stat(follow_symlinks=False).st_mode
                if stat.S_ISLNK(mode):
                    raise DirectoryRefused(f"{relative}: a symlink; a controller directory holds plain files only")
                if stat.S_ISDIR(mode):
                    if depth + 1 >= MAX_DEPTH:
                        raise DirectoryRefused(f"{relative}: folders nested deeper than {MAX_DEPTH}; refused")
                    pending.append((Path(entry.path), depth + 1))
                elif stat.S_ISREG(mode):
                    found.append(relative)
                else:
                    raise DirectoryRefused(f"{relative}: not a regular file (a {_kind(mode)}); refused")
    return sorted(found)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def seal_directory(directory) -> dict:
    """Write ``manifest.json``: every other file under ``directory`` with its size and SHA-256.

    Call it last, after every file of the export is written (a file written after it makes
    the directory refused at load, naming that file)."""
    directory = Path(directory)
    files = {}
    for relative in listed_files(directory):
        if relative == MANIFEST:
            continue
        data = read_bounded(directory / relative, limit_of(relative), name=relative)
        files[relative] = {"bytes": len(data), "sha256": sha256(data)}
    manifest = {"algorithm": "sha256", "files": files}
    (directory / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return manifest


def read_sealed_directory(directory) -> dict[str, bytes]:
    """Every file the manifest names, verified: relative path -> bytes."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DirectoryRefused(f"directory: {str(directory)!r} is not a folder")
    present = set(listed_files(directory))
    if MANIFEST not in present:
        raise DirectoryRefused(
            f"{MANIFEST}: missing; a controller exported before format 3 (or altered) is not loaded: re-export it, "
            "or call learning.sealed_directory.seal_directory on it if you vouch for its files"
        )
    expected = _manifest_files(read_bounded(directory / MANIFEST, limit_of(MANIFEST), name=MANIFEST))
    unexpected = sorted(present - set(expected) - {MANIFEST})
    if unexpected:
        raise DirectoryRefused(f"{unexpected[0]}: a file the manifest does not name; refused")
    contents = {}
    for relative, digest in expected.items():
        if relative not in present:
            raise DirectoryRefused(f"{relative}: named by the manifest but missing")
        data = read_bounded(directory / relative, limit_of(relative), name=relative)
        if sha256(data) != digest:
            raise DirectoryRefused(f"{relative}: its SHA-256 differs from the manifest's (changed since export)")
        contents[relative] = data
    return contents


def _manifest_files(data: bytes) -> dict[str, str]:
    try:
        manifest = json.loads(data)
        files = manifest["files"]
        digests = {str(name): str(entry["sha256"]) for name, entry in files.items()}
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
        raise DirectoryRefused(f"{MANIFEST}: not a manifest of {{'files': {{path: {{'sha256': ...}}}}}}") from None
    if manifest.get("algorithm") != "sha256":
        raise DirectoryRefused(f"{MANIFEST}: algorithm must be 'sha256', got {manifest.get('algorithm')!r}")
    return digests
