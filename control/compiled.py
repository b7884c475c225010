"""Compiled NLP functions, cached on disk by the hash of their generated C code.

CasADi's virtual machine spends about 80 % of a reactor solve evaluating the
Hessian and Jacobians; the same functions compiled with a C compiler run about five
times faster.  Compiling takes seconds, so the shared library is kept in a cache
directory (``MPC_FACTORY_CACHE``, default ``~/.cache/mpc-data-factory``) and reused by
every later process and worker whose NLP generates the same code.  Without a C
compiler the solver falls back to the virtual machine.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

COMPILE_FLAGS = ("-O1", "-shared", "-fPIC")


def cache_directory() -> Path:
    root = os.environ.get("MPC_FACTORY_CACHE") or Path.home() / ".cache" / "mpc-data-factory"
    path = Path(root) / f"casadi-{ca.__version__}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def compiled_nlp(nlp: dict, name: str) -> str | None:
    """Path of a shared library with ``nlp``'s functions, or None without a compiler."""
    cc = compiler()
    if cc is None:
        return None
    directory = cache_directory()
    with tempfile.TemporaryDirectory(dir=directory) as scratch:
        generator = ca.nlpsol(name, "ipopt", nlp)
        source_name = f"{name}.c"
        cwd = os.getcwd()
        try:
            os.chdir(scratch)  # generate_dependencies writes into the working directory
            generator.generate_dependencies(source_name)
        finally:
            os.chdir(cwd)
        source = Path(scratch) / source_name
        digest = hashlib.sha256(source.read_bytes() + " ".join(COMPILE_FLAGS).encode()).hexdigest()
        library = directory / f"{name}-{digest[:20]}.so"
        if library.exists():
            return str(library)
        partial = Path(scratch) / "partial.so"
        subprocess.run(
            [cc, *COMPILE_FLAGS, str(source), "-o", str(partial), "-lm"],
            check=True,
            capture_output=True,
        )
        # Another worker may have finished the same library meanwhile; replace is atomic.
        os.replace(partial, library)
    return str(library)
