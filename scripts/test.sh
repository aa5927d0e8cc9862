#!/usr/bin/env bash
# Runs the whole test suite (13.5 minutes on an idle 2-core machine, 2026-12-17). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python -m pytest -q "$@"
