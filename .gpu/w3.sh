# Device call 3 of the Warp run (see build_parts.sh): joins the parts, unpacks warp-lang, times Warp vs JAX.
set -u
cp .wpc/p2 /tmp/wp/ && ls -la /tmp/wp
s=$(cat /tmp/wp/p0 /tmp/wp/p1 /tmp/wp/p2 | sha256sum | cut -c1-16); echo "sha $s (want $(cat .wpc/sha))"
cat /tmp/wp/p0 /tmp/wp/p1 /tmp/wp/p2 | xz -dc -T0 | tar -xf - -C /tmp/site || exit 1
export PYTHONPATH=$PWD:/tmp/site
python3 -c "import warp as wp; wp.init(); print('warp', wp.__version__, wp.get_cuda_devices())" 2>&1 | tail -5
ITERS=${ITERS:-10} timeout 420 python3 .gpu/phys_warp.py 8192 2>&1 | grep -v "^W0000\|^I0000" | tee $OUT/phys_warp.txt | tail -40
nvidia-smi --query-gpu=name,driver_version --format=csv
