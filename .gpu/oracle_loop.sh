#!/bin/bash
# The closed loop with a perfect teacher on the device machine (the gpu preset, the shipped base models, 3 seeds,
# EMAC+ rows only, 128 episodes per family): what an update installs in the agent, paired with its BC start.
#   bash .gpu/oracle_loop.sh [seconds, default 560] [extra --config flags...]
# TEACHER=lm (the LM expert), ROWS="'frozen_llm',", WORKDIR=runs/x pick another teacher, rows or run directory
# (TEACHER=lm ROWS="'emac','oracle',": the method and its perfect-teacher control in one compiled program); the
# same command again on the warm machine resumes the run (--resume). $OUT/cache.txt: which programs the persistent
# compilation cache wrote and which it hit (JAX's compiler log), to see what a resumed call compiles again.
source .gpu/setup.sh
secs=${1:-560}; shift
wd=${WORKDIR:-runs/oracle}; resume=""; [ -f $wd/config.json ] && resume="--resume"
export JAX_DEBUG_LOG_MODULES=jax._src.compiler,jax._src.compilation_cache
timeout $secs python3 -m emac_jax.experiments.rt1_tamp --config.preset=gpu --workdir $wd $resume \
    "--config.rows=(${ROWS:-'emac',})" --config.seeds=3 --config.emac.teacher=${TEACHER:-oracle} \
    --config.emac.track_ref=True --config.eval.gif=False "$@" \
    > /tmp/log.txt 2>&1
echo "rc=$?" >> /tmp/log.txt
grep -E "Writing|cache hit|CACHE MISS" /tmp/log.txt | grep -v "< 2.00" | cut -c1-220 > $OUT/cache.txt
tr "\r" "\n" < /tmp/log.txt | grep -v "it/s\]$" | grep -v -i -e "warn" -e "^DEBUG" | tail -c 14000 \
    > $OUT/log_short.txt
for f in table.md table.json emac_metrics.jsonl config.json; do cp $wd/$f $OUT/ 2>/dev/null; done
find $wd -name "metrics.jsonl" | head -3 | while read f; do echo "== $f"; cat "$f"; done > $OUT/metrics_all.txt
tail -c 5000 $OUT/log_short.txt
