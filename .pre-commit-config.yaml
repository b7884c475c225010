# pre-commit install   (then every commit runs these; pre-commit run --all-files checks the tree)
# Local hooks run the venv's pinned tools (constraints.txt), the same that .ci/run uses, so a hook and CI
# never disagree on a version; mypy needs the project's dependencies (the pydantic plugin) anyway.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (the library packages, as configured in pyproject.toml)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
