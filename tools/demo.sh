#!/usr/bin/env bash
# The main job on a fresh machine: set up, generate a few synthetic captures (the station of
# paper §3 rendered with known truth), run the real multi-process station on them
# (launch/replay.yaml: players instead of cameras), and print the avatars it made.
# The subjects keep the face photo's proportions (`--photo-shape`): they look like the person.
#   bash tools/demo.sh [FOLDER] [COUNT]     (defaults: demo, 3)
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${1:-demo}
COUNT=${2:-3}
bash tools/setup.sh
AB=.venv/bin/avatarbooth
if [ "$(ls -d "$DEMO"/captures/*/ 2>/dev/null | wc -l)" -lt "$COUNT" ]; then
  echo "== generating $COUNT synthetic captures in $DEMO/captures"
  "$AB" synth --out "$DEMO/captures" --count "$COUNT" --seed 1 --photo-shape
fi
echo "== running the station (launch/replay.yaml) on $DEMO/captures"
"$AB" launch launch/replay.yaml --recordings "$DEMO/captures" --out "$DEMO/avatars" --store "$DEMO/store"
echo "== avatars"
"$AB" avatars "$DEMO/avatars"
