# ruff's lint (rules and exceptions: pyproject.toml [tool.ruff]) and formatter on every commit: `pip install pre-commit && pre-commit install`.
# .ci/run runs the same check on a fresh clone.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff
      - id: ruff-format
