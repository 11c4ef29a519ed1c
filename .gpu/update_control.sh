#!/bin/bash
# experiments/update_control.py on the device machine (the gpu preset, the shipped base models): what a fixed batch
# with a perfect teacher installs, per setting and trainable part; the log comes back under $OUT.
#   bash .gpu/update_control.sh [seconds, default 560] [update_control flags...]
source .gpu/setup.sh
secs=${1:-560}; shift
timeout $secs python3 experiments/update_control.py --config.preset=gpu --workdir runs/uc "$@" 2>&1 \
    | grep --line-buffered -v -i "warn" > $OUT/update_control.log
echo "rc=${PIPESTATUS[0]}" >> $OUT/update_control.log
tail -c 6000 $OUT/update_control.log
