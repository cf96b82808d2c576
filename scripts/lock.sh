#!/usr/bin/env bash
# Re-resolve requirements.lock (every distribution woundscan and its test tools install, pinned,
# with hashes) after a change to pyproject.toml's ranges. The bootstrap installs only from the lock;
# tests/test_lock.py fails while pyproject.toml and the lock disagree. Then regenerate the SOUP list.
#   make lock            # keep what is locked where the ranges still allow it
#   make lock UPGRADE=1  # take the newest releases the ranges allow
set -euo pipefail
cd "$(dirname "$0")/.."
uv=.venv/bin/uv
[ -x "$uv" ] || { echo "lock: $uv missing: run 'bash scripts/bootstrap.sh' first" >&2; exit 1; }
args=(pyproject.toml scripts/build-requirements.in --extra dev --generate-hashes --python-version 3.11
      --no-header --quiet -o requirements.lock.new)
[ "${UPGRADE:-0}" = 1 ] && args+=(--upgrade)
[ -f requirements.lock ] && [ "${UPGRADE:-0}" != 1 ] && cp requirements.lock requirements.lock.new
"$uv" pip compile "${args[@]}"
digest=$(.venv/bin/python -m scripts.soup --pyproject-digest)
{ printf '# woundscan lock: install with pip --require-hashes; regenerate with make lock (scripts/lock.sh).\n'
  printf '# pyproject-dependencies-sha256: %s\n' "$digest"
  grep -v '^# woundscan lock\|^# pyproject-dependencies-sha256' requirements.lock.new; } > requirements.lock
rm -f requirements.lock.new
echo "lock: wrote requirements.lock ($(grep -c '^[A-Za-z0-9]' requirements.lock) distributions); now reinstall: bash scripts/bootstrap.sh && .venv/bin/python -m scripts.soup"
