#!/usr/bin/env bash
# Proof that a new user's machine needs nothing beside the checkout: build a Debian 13 (trixie) root
# with debootstrap, give it python3, python3-venv, make, git and gcc, clone the repo into it and run
# `make demo` and `make test` there under chroot. Prints each step, the demo's last lines, pytest's
# summary line and the wall times; everything also goes to a log file.
#
#   sudo tools/fresh_machine.sh [--root DIR] [--keep] [--log FILE] [--until STEP] [--tests PATHS] [REPO]
#
#   REPO         path or URL to clone (default: the repository this script sits in)
#   --root DIR   where the Debian root lives (default /var/tmp/apro3d-fresh-root). An existing root
#                (one with /usr/bin/python3) is reused, so a rerun skips debootstrap
#   --keep       keep the root afterwards (default: remove it unless it existed before)
#   --log FILE   log file (default ./fresh_machine.log)
#   --until venv stop after `make venv` (with --tests PATHS: then run pytest on those paths only)
#
# OMP_NUM_THREADS, MKL_NUM_THREADS and NUMBA_NUM_THREADS, where set, are passed inside (nothing else
# of the caller's environment is). Needs root and debootstrap (apt-get install debootstrap). The
# clone is fresh each run (the root's /srv/apro3d is replaced), so each run downloads torch and
# spconv again (about 3 GB, minutes).
# Locally added CA certificates (/usr/local/share/ca-certificates) are copied in, so a TLS proxy that
# the host trusts is trusted inside too. Nothing outside the root is visible inside it.
set -euo pipefail

HERE="$(cd "$(dirname "$0")/.." && pwd)"
ROOT=/var/tmp/apro3d-fresh-root
KEEP=0
LOG="$PWD/fresh_machine.log"
UNTIL=all
TESTS=""
REPO="$HERE"
while [ $# -gt 0 ]; do
  case "$1" in
    --root) ROOT="$2"; shift 2 ;;
    --keep) KEEP=1; shift ;;
    --log) LOG="$2"; shift 2 ;;
    --until) UNTIL="$2"; shift 2 ;;
    --tests) TESTS="$2"; shift 2 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    -*) echo "fresh_machine.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) REPO="$1"; shift ;;
  esac
done
case "$UNTIL" in all|venv) ;; *) echo "fresh_machine.sh: --until expects 'venv' or 'all', got '$UNTIL'" >&2; exit 2 ;; esac
[ "$(id -u)" = 0 ] || { echo "fresh_machine.sh: needs root (debootstrap, chroot, mount)" >&2; exit 2; }
command -v debootstrap >/dev/null || { echo "fresh_machine.sh: needs debootstrap (apt-get install debootstrap)" >&2; exit 2; }

: > "$LOG"
say() { echo "[fresh_machine $(date -u +%H:%M:%S)] $*" | tee -a "$LOG"; }
T0=$(date +%s)
elapsed() { echo "$(( $(date +%s) - $1 )) s"; }

EXISTED=0
[ -x "$ROOT/usr/bin/python3" ] && EXISTED=1

MOUNTED=()
cleanup() {
  for ((i=${#MOUNTED[@]}-1; i>=0; i--)); do umount -l "${MOUNTED[$i]}" 2>/dev/null || true; done
  if [ "$KEEP" = 0 ] && [ "$EXISTED" = 0 ] && [ -d "$ROOT" ]; then
    say "removing $ROOT (pass --keep to keep it)"; rm -rf --one-file-system "$ROOT"
  fi
}
trap cleanup EXIT

if [ "$EXISTED" = 1 ]; then
  say "reusing the Debian root at $ROOT"
else
  say "debootstrap trixie into $ROOT"
  t=$(date +%s)
  mkdir -p "$ROOT"
  debootstrap --variant=minbase --include=python3,python3-venv,make,git,gcc,libc6-dev,ca-certificates \
    trixie "$ROOT" >>"$LOG" 2>&1
  say "debootstrap done in $(elapsed "$t")"
fi
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
  cp /usr/local/share/ca-certificates/*.crt "$ROOT/usr/local/share/ca-certificates/"
fi
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"

for m in proc sys dev; do
  mountpoint -q "$ROOT/$m" && continue
  case "$m" in
    proc) mount -t proc proc "$ROOT/proc" ;;
    sys) mount -t sysfs sys "$ROOT/sys" ;;
    dev) mount --rbind /dev "$ROOT/dev"; mount --make-rslave "$ROOT/dev" ;;
  esac
  MOUNTED+=("$ROOT/$m")
done

# a clean environment inside: nothing of the host's pip configuration or paths. The thread counts
# pass through where they are set (an empty OMP_NUM_THREADS is an error to libgomp, printed by every
# process), e.g. OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 on a machine busier than its cores
THREAD_ENV=()
for v in OMP_NUM_THREADS MKL_NUM_THREADS NUMBA_NUM_THREADS; do
  [ -n "${!v:-}" ] && THREAD_ENV+=("$v=${!v}")
done
inside() { chroot "$ROOT" /usr/bin/env -i HOME=/root PATH=/usr/local/bin:/usr/bin:/bin LANG=C.UTF-8 \
  "${THREAD_ENV[@]}" /bin/bash -c "$1"; }

say "packages inside: $(inside 'update-ca-certificates >/dev/null 2>&1; . /etc/os-release; echo "$PRETTY_NAME,"; python3 --version')"

say "cloning $REPO into $ROOT/srv/apro3d"
rm -rf "$ROOT/srv/apro3d"
mkdir -p "$ROOT/srv"
if [ -d "$REPO" ]; then
  git clone -q "$REPO" "$ROOT/srv/apro3d"
else
  inside "git clone -q '$REPO' /srv/apro3d"
fi
say "at commit $(git -C "$ROOT/srv/apro3d" log --oneline -1)"
inside 'test ! -e /srv/shared' || { say "a /srv/shared exists inside the root: remove it"; exit 1; }

run_step() {  # name, command inside /srv/apro3d
  local t rc
  t=$(date +%s)
  say "$1: $2"
  set +e
  inside "cd /srv/apro3d && $2" >>"$LOG" 2>&1
  rc=$?
  set -e
  say "$1: exit $rc after $(elapsed "$t")"
  return $rc
}

run_step "make venv" "make venv"
grep '^apro3d:' "$LOG" | tail -5
if [ "$UNTIL" = venv ]; then
  if [ -n "$TESTS" ]; then
    run_step "pytest $TESTS" ".venv/bin/python -m pytest -q $TESTS" || true
    say "pytest summary: $(grep -E '^(=+ )?[0-9]+ (passed|failed|error)' "$LOG" | tail -1)"
  fi
  say "stopped after make venv; total $(elapsed "$T0"); log $LOG"
  exit 0
fi
DEMO_RC=0; TEST_RC=0
run_step "make demo" "make demo" || DEMO_RC=$?
say "demo's last lines:"; tail -8 "$LOG" | sed 's/^/    /'
run_step "make test" "make test" || TEST_RC=$?
say "pytest summary: $(grep -E '^(=+ )?[0-9]+ (passed|failed|error)' "$LOG" | tail -1)"
say "total $(elapsed "$T0"); make demo exit $DEMO_RC, make test exit $TEST_RC; log $LOG"
[ "$DEMO_RC" = 0 ] && [ "$TEST_RC" = 0 ]
