#!/usr/bin/env bash
# Set up everything vecsurf needs on a fresh machine, then run one command.
#   bash tools/run.sh render [ARGS...]   render the bundled default scene (torus.exr, torus.png)
#   bash tools/run.sh test   [ARGS...]   run the whole test suite
#   bash tools/run.sh setup              only set up
# Set-up: an LLVM that Dr.Jit accepts (>= 16), a virtual environment in .venv,
# the package built and installed into it (skipped when nothing changed).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
venv="${VECSURF_VENV:-$here/.venv}"

have_llvm() {
  [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ] && return 0
  local f
  for f in /usr/lib/*/libLLVM-1[6-9]*.so* /usr/lib/*/libLLVM.so.1[6-9]* /usr/lib/*/libLLVM-2[0-9]*.so* \
           /usr/lib/*/libLLVM.so.2[0-9]* /usr/lib/llvm-1[6-9]/lib/libLLVM*.so* /usr/lib/llvm-2[0-9]/lib/libLLVM*.so*; do
    [ -e "$f" ] && return 0
  done
  return 1
}

if ! have_llvm; then
  echo "vecsurf: installing libllvm19 (Dr.Jit's LLVM backend needs LLVM >= 16)" >&2
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >/dev/null
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "vecsurf: creating the virtual environment $venv" >&2
  python3 -m venv "$venv"
fi
py="$venv/bin/python"

stamp="$venv/.vecsurf-installed"
digest="$(cat pyproject.toml CMakeLists.txt $(find plugin python -type f | sort) | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$digest" ]; then
  echo "vecsurf: building and installing the package (compiles the plugin, about a minute)" >&2
  "$py" -m pip install -q --upgrade pip
  "$py" -m pip install -q "scikit-build-core>=0.10" "nanobind>=2.0" "mitsuba==3.9.1" \
      "drjit==1.5.0" numpy OpenEXR matplotlib tqdm pytest pytest-timeout hypothesis cmake ninja \
      cadquery-ocp-novtk  # the cad extra: the STEP tests need Open CASCADE
  "$py" -m pip install -q --no-build-isolation --force-reinstall --no-deps .
  echo "$digest" > "$stamp"
fi

cmd="${1:-setup}"
shift || true
case "$cmd" in
  setup) ;;
  render) exec "$py" -m vecsurf render -o torus.exr "$@" ;;
  test)
    # One pytest process per test file, so that nothing a file leaves alive
    # reaches the next: Dr.Jit traces every live shape and emitter into every
    # later kernel (docs/robustness.md, "The test suite's processes"). A path
    # among the arguments runs pytest once, as asked.
    for a in "$@"; do
      case "$a" in tests*|*.py|*::*) exec "$py" -m pytest "$@" ;; esac
    done
    failed=()
    for f in tests/test_*.py; do
      rc=0
      "$py" -m pytest "$f" "$@" || rc=$?
      # (5: nothing collected, as with a -k that selects nothing in this file)
      if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then failed+=("$f (exit $rc)"); fi
    done
    if [ "${#failed[@]}" -gt 0 ]; then
      printf 'vecsurf: failed: %s\n' "${failed[@]}" >&2
      exit 1
    fi
    echo "vecsurf: every test file passed" ;;
  *) echo "usage: bash tools/run.sh {setup|render|test} [ARGS...]" >&2; exit 2 ;;
esac
