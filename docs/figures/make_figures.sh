#!/usr/bin/env bash
# The README's figures, one of each kind, made by the commands below (from the checkout's
# root: bash docs/figures/make_figures.sh). Each run folder is made in a temporary folder and
# the figure copied here under the name the README shows.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
# a run of the arm: states, tracking error, inputs, updates, sliding variable, filmstrip
mpcism-mj run arm_tracking --out arm --quiet --set "video.kind='filmstrip'"
for f in states tracking input updates sliding filmstrip; do cp "arm/$f.png" "$here/run_$f.png"; done
# the event-triggered scheme's trigger error against its threshold
mpcism-mj run cart_event_triggered --out et --quiet
cp et/updates.png "$here/run_event_triggered_updates.png"
# a comparison of stacks
mpcism-mj compare arm_tracking --out cmp > /dev/null
cp cmp/comparison.png "$here/comparison_arm.png"
# a grid campaign: histograms and the trade-off
mpcism-mj campaign cart_event_triggered --runs 8 --vary "sim.x0[0]=uniform(-2.4,-2.0)" \
    --grid "trigger.eps2=0.001,0.002,0.004" --workers 2 --out camp --quiet
cp camp/histograms.png "$here/campaign_histograms.png"
cp camp/tradeoff.png "$here/campaign_tradeoff.png"
# the failure boundary over two keys
mpcism-mj campaign arm_tracking --margin plant.payload_mass \
    --over "disturbance.frictionloss=0:4:3" --out margin --quiet
cp margin/margin_boundary.png "$here/margin_boundary.png"
ls -l "$here"/*.png
