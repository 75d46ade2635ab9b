# Issue 5's experiment grids on one GPU, cut down to fit a call: the variants of each experiment in EXPS train
# JOBS at a time (default 2; `--jobs`, one process per variant), each variant's SEEDS seeds (default 5) as one
# program (`train --seeds`), 128 envs x 10 cycles per epoch unless SIZE says otherwise (the thesis's epoch per run:
# SIZE="--num-envs 20 --n-cycles 5 --n-batches 400", 5,000 env steps and 2,000 updates of 256), each stopped by
# --max-minutes after the epoch that passes MINUTES. The experiments in EXPS
# run side by side, and exp6 (no training) beside them. MEM sets each process's memory share. 2026-12-14, H100:
# ten runs at once each got 640-930 env steps/s and 1-2 epochs in 4 minutes, against 9,000 for one run nearly
# alone, so keep JOBS x len(EXPS) small. SIZE overrides the epoch's size, HEDB the HED's images per call (one
# 1080x2060 image's first VGG layer holds 285 MB in bfloat16). LIMIT's SIGTERM stops every training
# and still writes the CSV and PNG of the epochs logged. RESUME=1 continues the runs an earlier call left in
# $HOME/x on the same warm machine (the scripts' --resume), each for MINUTES more. Needs the HED weights staged
# (bench/GPU_PLAN.md).
#   EXPS="exp1_rewards exp4_noise" JOBS=2 MINUTES=1 bash bench/gpu/experiments_gpu.sh
. bench/gpu/_env.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.05}
python -c "import matplotlib" 2>> $R/card.txt || echo "no matplotlib" >> $R/card.txt
FLAGS="${SIZE:---num-envs 128 --n-cycles 10} --epochs 100 --keep-checkpoints 1 --hed-batch ${HEDB:-32} --max-minutes ${MINUTES:-2}"
for e in $EXPS; do
  case $e in
    exp6*) timeout ${LIMIT:-300} python experiments/$e.py --out $HOME/x/$e > $R/$e.log 2>&1 & ;;
    *) timeout ${LIMIT:-300} python experiments/$e.py --seeds ${SEEDS:-5} --jobs ${JOBS:-2} --out $HOME/x/$e ${RESUME:+--resume} -- $FLAGS > $R/$e.log 2>&1 & ;;
  esac
done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
for e in $EXPS; do  # CSV, PNG, card and each run's log, as one archive: the device tool drops folders this deep
  (cd $HOME/x/$e && find . -maxdepth 4 \( -name '*.csv' -o -name '*.png' -o -name '*.json' -o -name metrics.jsonl \
    -o -name train.log \) -not -path '*/checkpoints/*' -print0 | tar --null -czf $R/$e.tgz --transform "s#^\.#$e#" -T -)
done
