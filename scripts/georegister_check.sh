#!/usr/bin/env bash
# Does georegister help? A three-day synthetic world, the map built with and without refining the
# geo-registration by day 2's GPS, the real-time layer scored on day 3 (whose GPS was not used).
#   bash scripts/georegister_check.sh [SEED] [OUT]      (default: 11 out/georegister_check)
set -euo pipefail
cd "$(dirname "$0")/.."
SEED=${1:-11}
OUT=${2:-out/georegister_check}
M=.venv/bin/mapstore
W=$OUT/world
mkdir -p "$OUT"
[ -f "$W/world.json" ] || $M synth "$W" --seed "$SEED" --length-m 200 --days 3 -q
S=$OUT/with/map.gpkg
N=$OUT/without/map.gpkg
rm -rf "$OUT/with" "$OUT/without"
mkdir -p "$OUT/with"
$M init "$S"
$M ingest "$S" "$W/day1/video.mp4" --gps "$W/day1/track.gpx" --drive day1 --vehicle v1
for d in day2 day3; do
  $M ingest "$S" "$W/$d/video.mp4" --gps "$W/$d/track.nmea" --drive "$d" --vehicle "v-$d"
done
$M reconstruct "$S" --drive day1 -q --truth "$W"
$M detect "$S" --drive day1 -q
$M detect "$S" --drive day3 -q
mkdir -p "$OUT/without"
cp "$S" "$N"
cp -r "$OUT/with/map_frames" "$OUT/without/map_frames"
echo "=== with georegister (day 2's GPS)"
$M georegister "$S" --drive day2 --truth "$W" -q
for store in "$S" "$N"; do
  [ "$store" = "$N" ] && echo "=== without georegister"
  echo -n "semantic layer: "
  $M build-map "$store" --truth "$W" -q | grep "against truth"
  $M train localizer "$store" -q > /dev/null
  echo -n "real-time layer, day 3: "
  $M observe "$store" --drive day3 --truth "$W" -q | grep "against truth"
done
