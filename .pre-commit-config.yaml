# `pre-commit install` once (pre-commit is on PyPI); then every commit runs what `make lint` runs.
# A local hook on the project's own ruff (.venv, pinned in constraints.txt): no hook download needed.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check (the rules in pyproject.toml)
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: house-rules
        name: short functions, no silenced types, docs that stand alone (tests/test_style.py)
        entry: .venv/bin/python -m pytest -q tests/test_style.py
        language: system
        pass_filenames: false
        types: [python]
