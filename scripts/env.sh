# Sourced by the quick-start scripts: make .venv with the project installed (idempotent).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
extras="${1:-}"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
# Reinstall only when pyproject.toml changed since the last install.
stamp=".venv/.installed${extras:+-$extras}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "installing into .venv (log: .venv/pip.log) ..."
  if ! .venv/bin/python -m pip install --disable-pip-version-check -e ".${extras:+[$extras]}" \
      >.venv/pip.log 2>&1; then
    tail -n 30 .venv/pip.log
    exit 1
  fi
  touch "$stamp"
fi
# shellcheck disable=SC1091
source .venv/bin/activate
