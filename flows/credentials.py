"""The compose stack's first service: refuse to start with the example's credentials.

``cp .env.example .env`` and ``docker compose up`` would otherwise run Postgres and the
Prefect API with passwords anyone can read in this repository.  A required variable of
compose (``${NAME:?...}``) refuses only an unset one, so the stack's roots
(``postgres``, ``dask-scheduler``, ``dashboard``) wait for this check to succeed
(``service_completed_successfully``)::

    python -m flows.credentials    # exit 1, one line naming the variable, on a placeholder
"""

from __future__ import annotations

import os
import sys

#: What every credential of ``.env.example`` holds (tests/test_compose.py checks it).
PLACEHOLDER_MARK = "change-me"
#: The credentials .env must set, and the part of each that is secret.
CREDENTIALS = {
    "POSTGRES_PASSWORD": lambda value: value,
    "PREFECT_AUTH_STRING": lambda value: value.partition(":")[2],  # user:password
}
MIN_SECRET_LENGTH = 12


def problems(environ: dict[str, str]) -> list[str]:
    """What is wrong with the credentials of ``environ``, one line each."""
    found = []
    for name, secret_of in CREDENTIALS.items():
        secret = secret_of(environ.get(name, ""))
        if PLACEHOLDER_MARK in secret:
            found.append(f"{name}: still the placeholder of .env.example; set a secret of your own in .env")
        elif len(secret) < MIN_SECRET_LENGTH:
            found.append(f"{name}: its secret must be at least {MIN_SECRET_LENGTH} characters, got {len(secret)}")
    return found


def main() -> int:
    found = problems(dict(os.environ))
    for line in found:
        print(f"refusing to start the stack: {line}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
