#!/usr/bin/env bash
# Runs the whole test suite (about 4-8 minutes on a 2-core machine). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python -m pytest -q "$@"
