#!/usr/bin/env bash
# Run `make test` (and optionally `make reproduce`) from a clean clone in a fresh minimal Debian root,
# the way a user with a new machine would.
#
#   scripts/fresh_debian.sh [OPTIONS] RELEASE [DIR]      as root; RELEASE is bookworm (12) or trixie (13)
#
# DIR (default /var/tmp/mfbench-RELEASE) holds:
#   pristine.tar  the minimal root: `debootstrap --variant=minbase RELEASE` plus only
#                 make git ca-certificates python3 python3-venv gcc (what a user has); made once, reused
#   root/         the root a run works in: unpacked from pristine.tar at the start of every run, so
#                 `make` has to apt-get everything else itself (--reuse keeps the previous run's root)
#   out/          the logs (test.log, reproduce.log) and, with --reproduce, results/ copied out
# The repository is cloned (git clone of this repository, then its committed HEAD or --ref checked
# out) into root/work/mfbench, and `make test` runs there under `env -i` (PATH, HOME, CI=true only) with
# every signal's default disposition, as from a login shell: a run started in the background by a
# script (`cmd &` without job control) would otherwise pass on an ignored SIGINT, and the test that
# interrupts a study would wait for a Ctrl-C its child cannot receive.
#
# Options (and their environment equivalents):
#   --ref REF        commit, branch or tag of this repository to test (MFBENCH_REF; default HEAD)
#   --reproduce      after `make test`, run `make reproduce` and copy results/ to OUT/results
#                    (MFBENCH_REPRODUCE=1); --quick runs `make reproduce QUICK=1` (QUICK=1)
#   --no-test        skip `make test` (with --reproduce: only reproduce)
#   --reuse          keep DIR/root from the previous run (its Debian packages; the clone is always new)
#                    instead of starting from pristine.tar (MFBENCH_REUSE=1)
#   --out DIR        where logs and results go (MFBENCH_OUT; default DIR/out)
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), PYTEST_ARGS (passed to make test).
# The exit status is the first failing make's (0 if all passed). /proc, /sys, /dev, /dev/pts and
# /dev/shm are mounted in the root while it runs and unmounted on exit.
set -euo pipefail

usage() { sed -n '2,29p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-2}"; }

repo="$(cd "$(dirname "$0")/.." && pwd)"
ref="${MFBENCH_REF:-HEAD}"
reproduce="${MFBENCH_REPRODUCE:-}"
quick="${QUICK:-}"
reuse="${MFBENCH_REUSE:-}"
out="${MFBENCH_OUT:-}"
run_test=1
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --ref) ref="$2"; shift 2 ;;
    --ref=*) ref="${1#*=}"; shift ;;
    --reproduce) reproduce=1; shift ;;
    --quick) quick=1; shift ;;
    --no-test) run_test=; shift ;;
    --reuse) reuse=1; shift ;;
    --out) out="$2"; shift 2 ;;
    --out=*) out="${1#*=}"; shift ;;
    -h|--help) usage 0 ;;
    -*) echo "error: unknown option $1" >&2; usage ;;
    *) args+=("$1"); shift ;;
  esac
done
[ ${#args[@]} -ge 1 ] && [ ${#args[@]} -le 2 ] || usage
release="${args[0]}"
case "$release" in
  bookworm|12) release=bookworm ;;
  trixie|13) release=trixie ;;
  *) echo "error: RELEASE must be bookworm or trixie, not '$release'" >&2; exit 2 ;;
esac
dir="${args[1]:-/var/tmp/mfbench-$release}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
root="$dir/root"
out="${out:-$dir/out}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
minimal=(make git ca-certificates python3 python3-venv gcc)

if [ "$(id -u)" -ne 0 ]; then
  echo "error: debootstrap, mount and chroot need root" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
sha="$(git -C "$repo" rev-parse --verify "$ref^{commit}")"

if ! command -v debootstrap >/dev/null 2>&1; then
  apt-get update -q
  apt-get install -y -q --no-install-recommends debootstrap
fi

mounted=()
cleanup() {
  for ((i = ${#mounted[@]} - 1; i >= 0; i--)); do
    umount "${mounted[$i]}" 2>/dev/null || umount -l "${mounted[$i]}" 2>/dev/null || true
  done
  mounted=()
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
mount_in() {  # mount_in TYPE|bind SOURCE TARGET
  mkdir -p "$3"
  if mountpoint -q "$3"; then echo "error: $3 is already mounted (another run?)" >&2; exit 1; fi
  if [ "$1" = bind ]; then mount --bind "$2" "$3"; mount --make-private "$3"; else mount -t "$1" "$2" "$3"; fi
  mounted+=("$3")
}
mount_all() {  # mount_all ROOT
  mount_in proc proc "$1/proc"
  mount_in bind /sys "$1/sys"
  mount_in bind /dev "$1/dev"
  mount_in bind /dev/pts "$1/dev/pts"
  mount_in tmpfs tmpfs "$1/dev/shm"
  cp /etc/resolv.conf "$1/etc/resolv.conf"
}
no_mounts_below() {  # refuse to delete a root something is still mounted in
  if grep -q " $1/" /proc/self/mountinfo; then
    echo "error: something is still mounted below $1; unmount it first" >&2; exit 1
  fi
}

# 1. the pristine minimal root, made once
if [ ! -f "$dir/.pristine-done" ]; then
  stage="$dir/pristine.stage"
  no_mounts_below "$stage"
  rm -rf "$stage"
  echo "== debootstrap --variant=minbase $release $stage ($mirror)"
  debootstrap --variant=minbase "$release" "$stage" "$mirror"
  mount_all "$stage"
  echo "== apt-get install ${minimal[*]} (the user's minimal set)"
  chroot "$stage" apt-get update -q
  chroot "$stage" apt-get install -y -q --no-install-recommends "${minimal[@]}"
  chroot "$stage" apt-get clean
  cleanup
  rm -f "$stage/etc/resolv.conf"
  tar --numeric-owner -C "$stage" -cpf "$dir/pristine.tar" .
  rm -rf "$stage"
  echo "$release ${minimal[*]} $(date -u +%FT%TZ)" > "$dir/.pristine-done"
fi

# 2. the root this run works in
no_mounts_below "$root"
if [ -z "$reuse" ] || [ ! -d "$root/etc" ]; then
  echo "== fresh root $root from $dir/pristine.tar"
  rm -rf "$root"
  mkdir -p "$root"
  tar --numeric-owner -C "$root" -xpf "$dir/pristine.tar"
else
  echo "== reusing $root (packages from the previous run stay installed)"
fi
mount_all "$root"

# 3. a clean clone of the committed tree
dest="$root/work/mfbench"
rm -rf "$dest"
mkdir -p "$root/work"
echo "== git clone $repo at $sha ($ref)"
git clone -q --no-hardlinks --no-checkout "$repo" "$dest"
git -C "$dest" checkout -q --detach "$sha"

# 4. make test / make reproduce in a clean environment
rm -rf "$out"
mkdir -p "$out"
echo "$release $sha $(date -u +%FT%TZ)" > "$out/run.txt"
in_root() {  # in_root LOG COMMAND...: run COMMAND in the clone under env -i, output to the terminal and LOG
  local start=$SECONDS status
  set +e
  chroot "$root" /usr/bin/env --default-signal -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
      HOME=/root CI=true /bin/sh -c 'cd /work/mfbench && exec "$@"' sh "${@:2}" 2>&1 | tee "$1"
  status=${PIPESTATUS[0]}
  set -e
  echo "== ${*:2}: exit status $status after $((SECONDS - start)) s" | tee -a "$out/run.txt"
  return "$status"
}
status=0
if [ -n "$run_test" ]; then
  echo "== make test on $release"
  in_root "$out/test.log" make test ${PYTEST_ARGS:+"PYTEST_ARGS=$PYTEST_ARGS"} || status=$?
fi
if [ -n "$reproduce" ]; then
  echo "== make reproduce${quick:+ QUICK=1} on $release"
  rstatus=0
  in_root "$out/reproduce.log" make reproduce ${quick:+QUICK=1} || rstatus=$?
  [ "$status" -ne 0 ] || status=$rstatus
  mkdir -p "$out/results"
  src="$dest/results"
  [ -z "$quick" ] || src="$dest/results/_quick"
  tar -C "$src" --exclude=_cache --exclude=_quick -cf - . | tar -C "$out/results" -xf -
  echo "== results copied to $out/results"
fi
echo "== $release: exit status $status (logs in $out)"
exit "$status"
