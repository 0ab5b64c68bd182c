#!/usr/bin/env bash
# Set up everything the tests need on a fresh machine, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install -q -e ".[test]"
# CHOLMOD for the big sheets' factorizations (solver/numerics/linsolve.py): scikit-sparse builds against Debian's
# SuiteSparse; OpenBLAS replaces the reference BLAS CHOLMOD would otherwise run on (2.2x slower at 41x41). Optional:
# without it the solver uses QDLDL, so a failed build only warns.
if [ ! -e /usr/include/suitesparse/cholmod.h ] && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsuitesparse-dev libopenblas0-serial >/dev/null; } \
    || echo "SuiteSparse not installed: the solver falls back to QDLDL" >&2
fi
python3 -m pip install -q -e ".[fast]" || echo "scikit-sparse not installed: the solver falls back to QDLDL" >&2
# browser tests drive Debian's chromium through Playwright (playwright cannot download a browser here)
if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
exec python3 -m pytest -q "$@"
