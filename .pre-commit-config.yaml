# The checks of scripts/test, before each commit: `pip install pre-commit && pre-commit install`.
# Local hooks (language: system) run the ruff, mypy and cargo of the development environment
# (`pip install -e ".[test]"` and a Rust toolchain with rustfmt and clippy), so the versions
# are the ones of the environment the tests run in, not a second set kept here.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types_or: [python, pyi]
        files: ^(python|tests|benchmarks|dev|docs)/  # the folders scripts/test checks
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types_or: [python, pyi]
        files: ^(python|tests|benchmarks|dev|docs)/  # the folders scripts/test checks
      - id: mypy
        name: mypy python/formation_gym
        entry: mypy python/formation_gym
        language: system
        types_or: [python, pyi]
        files: ^python/
        pass_filenames: false  # the package as a whole: imports are followed across files
      - id: cargo-fmt
        name: cargo fmt --check
        entry: cargo fmt --all -- --check
        language: system
        types: [rust]
        pass_filenames: false
      - id: cargo-clippy
        name: cargo clippy -D warnings
        entry: cargo clippy --workspace --all-targets -- -D warnings
        language: system
        types: [rust]
        pass_filenames: false
