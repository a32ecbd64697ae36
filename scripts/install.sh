#!/usr/bin/env bash
# Idempotent set-up: Debian packages (only the missing ones), then a venv that sees them, then the
# project itself in editable mode without letting pip touch numpy/scipy/dolfinx.
set -euo pipefail
venv="$1"; shift
missing=()
for pkg in "$@"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -ne 0 ]; then echo "error: need root to apt-get install ${missing[*]}" >&2; exit 1; fi
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q
  apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
if [ ! -x "$venv/bin/python" ]; then
  /usr/bin/python3 -m venv --system-site-packages "$venv"
fi
"$venv/bin/pip" install -q --no-deps --no-build-isolation -e .
# Refuse to continue if pip ever pulled a numpy that shadows Debian's.
"$venv/bin/python" - <<'PY'
import numpy, sys
if not numpy.__file__.startswith("/usr/lib/python3/dist-packages"):
    sys.exit(f"error: numpy comes from {numpy.__file__}, not Debian's; remove it from the venv")
PY
