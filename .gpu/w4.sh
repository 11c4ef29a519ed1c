# #8's paper_scale rows on an H100 (after w1 installed .whl; skipped on other cards).
set -u
export PYTHONPATH=$PWD:/tmp/site
nvidia-smi --query-gpu=name --format=csv,noheader | grep -q H100 || { echo "not an H100: skipped"; exit 0; }
timeout 280 python3 experiments/benchmarks/paper_scale.py --rows dpo --microbatches 8 --remat dots --steps 3 \
  --json $OUT/paper_scale_h100_dpo_mb8_dots_s30.json 2>&1 | grep -v "^W0000\|^I0000" | tail -25
timeout 230 python3 experiments/benchmarks/paper_scale.py --rows lora --lora-batch 8 --remat dots_no_batch \
  --attention cudnn --json $OUT/paper_scale_h100_lora_b8_dnb_cudnn_s30.json 2>&1 | grep -v "^W0000\|^I0000" | tail -25
echo W4 DONE
