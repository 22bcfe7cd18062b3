#!/usr/bin/env bash
# Shows that incom[dev] resolves on Python 3.12 (pyproject's upper bound) without installing anything; the only
# wheels downloaded are setuptools and packaging, to build incom's own metadata.
# fast-deps reads each wheel's METADATA by HTTP range requests: the index has no PEP 658 metadata files, so a
# plain --dry-run would download every wheel (1.9 GB, CUDA torch and its nvidia-* wheels included).
# No 3.12 interpreter on the machine: skipped with a SKIP line, as the interpreter is the machine's, not ours.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python312() {
  local py
  for py in "${PYTHON312:-}" "$(command -v python3.12 || true)" \
            "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12; do
    # a pyenv shim exists even where no 3.12 is selected: ask the interpreter itself
    if [ -n "$py" ] && "$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then
      echo "$py"
      return
    fi
  done
}

py=$(find_python312)
if [ -z "$py" ]; then
  echo "SKIP Python 3.12 resolve check: no python3.12 on PATH or under ${PYENV_ROOT:-$HOME/.pyenv}/versions"
  exit 0
fi
report=$(mktemp)
trap 'rm -f "$report"' EXIT
# -qq: pip's warnings here are the machine's empty local index folders and fast-deps' own "experimental"
.venv/bin/pip --python "$py" install -qq --dry-run --ignore-installed --use-feature=fast-deps \
  --report "$report" ".[dev]"
"$py" - "$report" <<'EOF'
import json, re, sys
picked = {re.sub(r"[-_.]+", "-", i["metadata"]["name"]).lower(): i["download_info"]["url"].rsplit("/", 1)[-1]
          for i in json.load(open(sys.argv[1]))["install"]}
print(f"Python {sys.version.split()[0]}: incom[dev] resolves ({len(picked)} packages):",
      ", ".join(picked[k] for k in ("torch", "sapien", "mani-skill", "mplib")))
EOF
