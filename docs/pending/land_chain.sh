#!/bin/bash
# After chain5.sh (the paper-options model): export weights/cpu in the landing worktree, the real-frame
# recon, the patched tree's unseen set, then the headline reports (two single-thread processes).
set -u
cd /work/land
export PYTHONPATH=/work/land
OC=/work/main/.venv/bin/occtens; PY=/work/main/.venv/bin/python
L=/work/runs/world2/land.log
while pgrep -f "world2/chain5.sh" >/dev/null; do sleep 15; done
grep -q "to step 1200" /work/runs/world2/paper.log || { echo "paper not at 1200 $(date -u)" >> $L; exit 1; }
echo "export start $(date -u)" >> $L
if [ ! -f /work/runs/world2/export.done ]; then
$OC export-weights --world /work/runs/world2/world --out weights/cpu --force --data /work/runs/world2/synth.json \
  --split val --eval-windows 16 --device cpu --synth-args '--seed 0' --world-wall-minutes 126 \
  --tokenizer-wall-minutes 285 --threads 2 --no-progress \
  --world-command 'occtens train world --preset shipped --data synth.json --tokenizer TOK_RUN --out RUN --max-minutes 70' \
  --world-command 'occtens train world --data synth.json --tokenizer TOK_RUN --out RUN --resume --max-minutes 53' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --max-minutes 80' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --resume --max-minutes 138' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --resume --max-minutes 23' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --resume --max-minutes 72' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --resume --max-minutes 21' \
  --tokenizer-command 'occtens train tokenizer --preset shipped --data synth.json --out RUN --resume --max-minutes 48' \
  >> $L 2>&1 && touch /work/runs/world2/export.done
fi
[ -f /work/runs/world2/export.done ] || { echo "export failed $(date -u)" >> $L; exit 1; }
echo "export end $(date -u)" >> $L
# weights/paper-cpu: the paper-options run's files, as before
rm -rf weights/paper-cpu && mkdir -p weights/paper-cpu
cp -r /work/runs/world2/paper/{config.json,model.safetensors,motion_tokenizer.json,run.json,metrics.csv,tokenizer} weights/paper-cpu/
[ -f /tmp/hr/real.json ] || $PY scripts/real_fixture_index.py --out /tmp/hr/real --index /tmp/hr/real.json >> $L 2>&1
$OC eval recon --checkpoint weights/cpu/tokenizer --data /tmp/hr/real.json --out docs/results/headline/real/recon.json >> $L 2>&1
U=/work/runs/world2/unseen_synth
[ -f /work/runs/world2/unseen.json ] || { $OC synth --unseen --val-scenes 12 --out $U --workers 2 --quiet >> $L 2>&1 && \
  $OC index --source occ3d --root $U --out /work/runs/world2/unseen.json >> $L 2>&1; }
echo "measure start $(date -u)" >> $L
H=/work/runs/world2/headline; mkdir -p $H
( $PY scripts/measure_headline.py --data /work/runs/world2/synth.json --out $H/default --paper /work/runs/world2/paper --only-model own
  $PY scripts/measure_headline.py --data /work/runs/world2/unseen.json --out $H/unseen --paper /work/runs/world2/paper --only-model own ) >> $H/own.log 2>&1 &
( for s in default unseen; do
    while [ ! -f $H/$s/forecast_tokenized-ego-warp-gt.json ]; do sleep 20; done
    d=/work/runs/world2/synth.json; [ $s = unseen ] && d=/work/runs/world2/unseen.json
    $PY scripts/measure_headline.py --data $d --out $H/$s --paper /work/runs/world2/paper --only-model gt
  done ) >> $H/gt.log 2>&1 &
wait
echo "measure end $(date -u)" >> $L
