# The checks .ci/run makes before the tests, run on each commit: `pip install pre-commit && pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: fast-tests
        name: fast test tier
        entry: python -m pytest -m "not slow" -q
        language: system
        pass_filenames: false
        stages: [pre-push]
