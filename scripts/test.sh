#!/usr/bin/env bash
# Lints the tree with ruff (pyproject.toml [tool.ruff]), then runs the whole test suite (6-12 minutes on
# 2 cores). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q "$@"
