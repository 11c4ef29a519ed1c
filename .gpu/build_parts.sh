#!/bin/bash
# Developer tooling for the workplace's device tool (not part of the package): rebuilds, on this machine, the ignored
# carry parts that a GPU run of MuJoCo Warp needs, since the device machine has no warp-lang and one call carries at
# most 64 MiB. Makes .whl/ (../shared/device/wheels.sh) and warp-lang 1.20.1 (examples and tests dropped) as one
# tar.xz split into .wpa/p0 (18 MiB, travels with .whl), .wpb/p1 (59 MiB) and .wpc/p2 (the rest); about 7 min.
# Then, each call within the device's 30 s idle window:
#   run `bash .gpu/w1.sh` carry [".whl",".gpu",".wpa"]; `bash .gpu/w2.sh` carry [".wpb"];
#   `bash .gpu/w3.sh` carry [".wpc",".gpu"] (Warp vs JAX env physics at batch 8192); `bash .gpu/w4.sh` (#8's rows).
set -euo pipefail
cd "$(dirname "$0")/.."
for p in /.whl/ /.wpa/ /.wpb/ /.wpc/; do grep -qx "$p" .git/info/exclude 2>/dev/null || echo "$p" >> .git/info/exclude; done
bash ../shared/device/wheels.sh
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$tmp" warp-lang==1.20.1
mkdir "$tmp/x" && (cd "$tmp/x" && unzip -q "$tmp"/warp_lang-*.whl && rm -rf warp/examples warp/tests)
tar -C "$tmp/x" -cf - . | xz -9 -T2 > "$tmp/warp.tar.xz"
mkdir -p .wpa .wpb .wpc
dd if="$tmp/warp.tar.xz" of=.wpa/p0 bs=1M count=18 status=none
dd if="$tmp/warp.tar.xz" of=.wpb/p1 bs=1M skip=18 count=59 status=none
dd if="$tmp/warp.tar.xz" of=.wpc/p2 bs=1M skip=77 status=none
sha256sum "$tmp/warp.tar.xz" | cut -c1-16 > .wpc/sha
rm -rf "$tmp"
du -sh .whl .wpa .wpb .wpc
