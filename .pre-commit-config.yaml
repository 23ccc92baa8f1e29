# The same checks as CI (run.sh test): ruff's linter and formatter, at the version requirements.txt pins.
#   pip install pre-commit && pre-commit install
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
