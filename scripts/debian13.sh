#!/usr/bin/env bash
# Run the FEM reference tests on Debian 13 (trixie: dolfinx 0.9, gmsh 4.13, numpy 2) in a chroot.
#
#   scripts/debian13.sh [DIR]        as root; DIR defaults to /var/tmp/mfbench-trixie
#
# 1. debootstrap trixie DIR (installs debootstrap with apt-get if missing; reuses DIR if it is done),
# 2. apt-get install the Debian packages the benchmark needs inside the chroot,
# 3. copies the repository (without .git, .venv, caches) to DIR/work/mfbench,
# 4. runs  python3 -m pytest tests/test_fem.py tests/test_gmsh_geometry.py  there with CI=true
#    (a missing dolfinx fails instead of skipping) and PYTHONPATH=the copied repository.
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), PYTEST_ARGS (extra arguments).
# The exit status is pytest's. /proc, /sys, /dev and /dev/pts are mounted in the chroot while it
# runs and unmounted on exit.
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
root="${1:-/var/tmp/mfbench-trixie}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
packages=(python3-dolfinx python3-gmsh python3-meshio python3-scipy python3-pytest python3-pandas
          python3-matplotlib python3-tqdm python3-dev gcc libc6-dev)

if [ "$(id -u)" -ne 0 ]; then
  echo "error: debootstrap, mount and chroot need root" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive

if ! command -v debootstrap >/dev/null 2>&1; then
  apt-get update -q
  apt-get install -y -q --no-install-recommends debootstrap
fi

# 1. base system
if [ ! -f "$root/.mfbench-base-done" ]; then
  mkdir -p "$root"
  echo "== debootstrap trixie $root ($mirror)"
  debootstrap --variant=minbase trixie "$root" "$mirror"
  touch "$root/.mfbench-base-done"
fi

mounted=()
cleanup() {
  for ((i = ${#mounted[@]} - 1; i >= 0; i--)); do
    umount -l "${mounted[$i]}" 2>/dev/null || true
  done
}
trap cleanup EXIT
mount_in() {  # mount_in TYPE_OR_BIND SOURCE TARGET
  mkdir -p "$3"
  if mountpoint -q "$3"; then return; fi
  if [ "$1" = bind ]; then mount --bind "$2" "$3"; else mount -t "$1" "$2" "$3"; fi
  mounted+=("$3")
}
mount_in proc proc "$root/proc"
mount_in bind /sys "$root/sys"
mount_in bind /dev "$root/dev"
mount_in bind /dev/pts "$root/dev/pts"
cp /etc/resolv.conf "$root/etc/resolv.conf"

# 2. packages
if [ ! -f "$root/.mfbench-packages-done" ] || [ "$(cat "$root/.mfbench-packages-done")" != "${packages[*]}" ]; then
  echo "== apt-get install ${packages[*]}"
  echo "deb $mirror trixie main" > "$root/etc/apt/sources.list"
  chroot "$root" apt-get update -q
  chroot "$root" apt-get install -y -q --no-install-recommends "${packages[@]}"
  echo "${packages[*]}" > "$root/.mfbench-packages-done"
fi

# 3. a fresh copy of the repository
dest="$root/work/mfbench"
rm -rf "$dest"
mkdir -p "$dest"
tar -C "$repo" --exclude=.git --exclude=.venv --exclude=__pycache__ --exclude=.pytest_cache \
    --exclude='results/_cache' --exclude='results/_quick' -cf - . | tar -C "$dest" -xf -

# 4. the FEM test subset
chroot "$root" python3 -c 'import dolfinx, gmsh, numpy; print("dolfinx", dolfinx.__version__, "gmsh", gmsh.__version__, "numpy", numpy.__version__)'
set +e
chroot "$root" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root CI=true \
    PYTHONPATH=/work/mfbench OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 \
    /bin/sh -c "cd /work/mfbench && python3 -m pytest -q -p no:cacheprovider tests/test_fem.py tests/test_gmsh_geometry.py ${PYTEST_ARGS:-}"
status=$?
set -e
echo "== pytest exit status on Debian 13: $status"
exit "$status"
