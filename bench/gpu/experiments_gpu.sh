# Issue 5's experiment grids on one GPU, cut down to fit a call: every variant of each experiment in EXPS trains
# at once (`--jobs`, one process per variant, all sharing the card), 1 seed, 128 envs x 10 cycles per epoch
# (64k env steps, 400 updates), stopped by --max-minutes after the epoch that passes MINUTES. exp6 (no training)
# runs beside them. --jobs 16 exceeds every grid's runs, so all start at once; MEM sets each one's memory
# share. Needs the HED weights staged (bench/GPU_PLAN.md).
#   EXPS="exp1_rewards exp2_obs_goal exp3_her exp4_noise" MINUTES=1.5 bash bench/gpu/experiments_gpu.sh  (17 runs)
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
export MJX_DECLUTTER_CACHE=${MJX_DECLUTTER_CACHE:-$HOME/.mjxd} XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.05}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
python -c "import matplotlib" 2>> $R/card.txt || echo "no matplotlib" >> $R/card.txt
FLAGS="--num-envs 128 --n-cycles 10 --epochs 100 --keep-checkpoints 1 --hed-batch 32 --max-minutes ${MINUTES:-2}"
for e in $EXPS; do
  case $e in
    exp6*) timeout ${LIMIT:-300} python experiments/$e.py --out $HOME/x/$e > $R/$e.log 2>&1 & ;;
    *) timeout ${LIMIT:-300} python experiments/$e.py --seeds 1 --jobs 16 --out $HOME/x/$e -- $FLAGS > $R/$e.log 2>&1 & ;;
  esac
done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
for e in $EXPS; do  # CSV, PNG, card and each run's log; the checkpoints stay behind
  mkdir -p $R/$e && (cd $HOME/x/$e && find . -maxdepth 3 \( -name '*.csv' -o -name '*.png' -o -name '*.json' \
    -o -name metrics.jsonl -o -name train.log \) -not -path '*/checkpoints/*' -print0 | tar --null -cf - -T - \
    | tar -xf - -C $R/$e)
done
