# The lint CI runs (.ci/run): ruff's checks and formatter with the rules of pyproject.toml.
# The rev matches the ruff the dev extra installs here (ruff --version).
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
      - id: ruff-format
  # Commit subjects of at most 72 characters (install with: pre-commit install --hook-type commit-msg).
  - repo: local
    hooks:
      - id: subject-length
        name: commit subject at most 72 characters
        language: pygrep
        entry: '\A[^\n]{73,}'
        args: [--multiline]
        stages: [commit-msg]
