#!/usr/bin/env bash
# Bootstraps mi-btf on a fresh Debian machine, then runs one job.
#   ./run.sh demo        synthesise -> compress -> render -> compare on a sample material
#   ./run.sh test        the test suite
#   ./run.sh bench       the benchmarks in benchmarks/
#   ./run.sh mi-btf ...  any mi-btf subcommand inside the environment
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$PWD
VENV=${MI_BTF_VENV:-$ROOT/.venv}
PY=${PYTHON:-python3}

as_root() {
    if [ "$(id -u)" = 0 ]; then "$@"
    elif command -v sudo >/dev/null 2>&1; then sudo "$@"
    else echo "mi-btf: root is needed to run: $*" >&2; exit 1; fi
}
apt_updated=0
apt_install() {
    if [ $apt_updated = 0 ]; then as_root apt-get update -qq; apt_updated=1; fi
    DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "$@" >/dev/null
}

# Dr.Jit's LLVM back end needs libLLVM >= 16 (Debian bookworm ships 14/15 by default).
if [ -z "${DRJIT_LIBLLVM_PATH:-}" ] && ! /sbin/ldconfig -p 2>/dev/null | grep -Eq 'libLLVM(-|\.so\.)(1[6-9]|[2-9][0-9])'; then
    echo "mi-btf: installing libllvm19 (Dr.Jit needs LLVM >= 16)" >&2
    apt_install libllvm19
fi

# The WebGL tests and the stream benchmark drive Debian's Chromium (Playwright cannot download one here).
if [ ! -x /usr/bin/chromium ] && { [ "${1:-demo}" = test ] || [ "${1:-demo}" = bench ]; }; then
    echo "mi-btf: installing chromium (for the WebGL tests)" >&2
    apt_install chromium
fi

if ! "$PY" -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null; then
    echo "mi-btf: Python >= 3.11 is required ($PY is $("$PY" --version 2>&1))" >&2; exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV" 2>/dev/null || { apt_install python3-venv; rm -rf "$VENV"; "$PY" -m venv "$VENV"; }
fi
stamp=$VENV/.mi-btf-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e ".[test,web,bench]"
    touch "$stamp"
fi
# three.js for the static site and its browser tests: npm, from package.json and its lockfile.
if [ ! -f node_modules/three/build/three.module.js ] || [ package-lock.json -nt node_modules/.package-lock.json ]; then
    command -v npm >/dev/null 2>&1 || apt_install nodejs npm
    npm ci --no-audit --no-fund --loglevel=error
fi
export PATH=$VENV/bin:$PATH

job=${1:-demo}; shift || true
case "$job" in
    demo)  exec mi-btf demo "$@" ;;
    # one worker per core and one more (pytest-xdist; the browser tests mostly wait on a throttled
    # network), a test file per worker so module fixtures are built once, the slowest files first
    # (tests/conftest.py: SLOW_FIRST); MI_BTF_TEST_WORKERS=0 runs in this process
    test)  exec python -m pytest -n "${MI_BTF_TEST_WORKERS:-$(( $(nproc) + 1 ))}" --dist loadfile \
                --no-loadscope-reorder "$@" ;;
    bench) for b in benchmarks/*_bench.py; do python "$b" "$@"; done ;;
    mi-btf) exec mi-btf "$@" ;;
    *) exec "$job" "$@" ;;
esac
