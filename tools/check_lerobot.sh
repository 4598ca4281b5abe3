#!/usr/bin/env bash
# `make check-lerobot`: the real lerobot (0.6.1, its own venv) loads our v3.0 and v2.1 exports.
# Simulates two short episodes, runs the pipeline, exports both versions and runs tools/check_lerobot.py
# in lerobot's venv (v2.1 through lerobot's own v2.1 -> v3.0 converter). Needs the project venv (ANNOTATE).
#   LEROBOT_VENV  where lerobot's venv is (made by tools/lerobot_venv.sh when missing; default .venv-lerobot)
#   CHECK_DIR     scratch folder (default: a fresh temporary one, removed afterwards)
set -euo pipefail
cd "$(dirname "$0")/.."
ANNOTATE=${ANNOTATE:-.venv/bin/annotate}
export LEROBOT_VENV=${LEROBOT_VENV:-$PWD/.venv-lerobot}
export MUJOCO_GL=${MUJOCO_GL:-egl}
start=$(date +%s)
bash tools/lerobot_venv.sh
dir=${CHECK_DIR:-$(mktemp -d)}
[ -n "${CHECK_DIR:-}" ] || trap 'rm -rf "$dir"' EXIT
"$ANNOTATE" sim --episodes 2 --seconds 6 --resolution 160x120 --out "$dir/logs" >/dev/null
"$ANNOTATE" run "$dir"/logs/*.mcap --pipeline pipelines/sim_food_preparation.toml --work "$dir/work" --out "$dir/shards" >/dev/null
"$ANNOTATE" export --shards "$dir/shards" --format lerobot --version v3.0 --out "$dir/lerobot_v30"
"$ANNOTATE" export --shards "$dir/shards" --format lerobot --version v2.1 --out "$dir/lerobot_v21"
(cd "$dir" && "$LEROBOT_VENV/bin/python" "$OLDPWD/tools/check_lerobot.py" --shards "$dir/shards" "$dir/lerobot_v30" "$dir/lerobot_v21")
echo "check-lerobot: $(( $(date +%s) - start )) s"
