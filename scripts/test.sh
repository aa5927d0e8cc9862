#!/usr/bin/env bash
# Runs the whole test suite (about 10 minutes on an idle 2-core machine). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python -m pytest -q "$@"
