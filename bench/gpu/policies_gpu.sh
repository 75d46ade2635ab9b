# Issue 32 (item 3) on one GPU: the CPU recipes of bench/RESULTS.md (sessions 11, 25 and 29) on the card, SEEDS
# seeds each: per recipe, a DAgger clone of the sweep for 9 epochs, then a fine-tuning stage (--init-from, Q-filter
# on, cloning weight 1) to epoch 18, with one count in its reward. RECIPES picks them (default "fine regions"):
#   rays:    the ray-cast oracle (--ray-count 60, no perception loop), session 11's recipe;
#   regions: the depth-region count of the camera's depth image, every episode (--count-every episode), session 25's;
#   fine:    the same with depth_regions_fine, the thresholds chosen in session 29.
# Each stage is one program of the SEEDS runs (`train --seeds`; the stage's run i starts from the clone's run of the
# same seed); the fine-tuning program compiles into the persistent cache (train --compile-only) while the clone
# trains. Every stage resumes what an earlier call on the same warm machine left in $HOME/pol (its newest
# checkpoint; a finished stage is skipped in a second), so a recipe longer than one call's LIMIT runs as the same
# command again in the next call. Session 28's call ended in the tuning stage's compile (169 s); session 27 ran
# each seed as a process of its own: 11 processes compiled for 160-180 s each at once and then took 60-93 s per
# 4,000-step epoch, reaching epoch 2-3 of 9 in 440 s (bench/results/policies_gpu_h200_s27).
# (Session 28's call trained the push recipe beside them: it ships as `push`.) Only the policies come back (each run's
# policy/ and metrics.jsonl, one archive); evaluate them with revealed_many_gpu.sh or objects_revealed.py.
#   SEEDS=5 LIMIT=540 bash bench/gpu/policies_gpu.sh
. bench/gpu/_env.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.25}
D=$HOME/pol
F="--preset multi --impl jax --num-envs 16 --n-cycles 5 --reward exp1 --obs-time --demo-envs 4 --bc-weight 10 \
  --action-l2 0 --no-bc-q-filter --demo-fraction 0.25 --dagger --no-progress --keep-checkpoints 1 --keep-policies 1 \
  --seed 0 --seeds ${SEEDS:-5}"
E="--count-every episode --renderer egl"
declare -A COUNT=([rays]="--ray-count 60 --no-perceive" [regions]="--count-source depth_regions $E"
                  [fine]="--count-source depth_regions_fine $E")
saved() {  # whether the runs in logdir $1 hold a checkpoint (an earlier call's stage to resume)
  python -c "import glob, sys; from mjx_declutter.checkpoint import latest_epoch
sys.exit(not any(latest_epoch(d) is not None for d in glob.glob(sys.argv[1] + '/seed*')))" $1
}
stage() {  # $1 = logdir, $2 = log name, the rest: a new run's own flags (dropped when it resumes)
  local l=$1 log=$2; shift 2
  if saved $l; then python -m mjx_declutter.train $F $C $S --resume --logdir $l >> $log 2>&1
  else python -m mjx_declutter.train $F $C $S "$@" --logdir $l > $log 2>&1; fi
}
pipeline() {  # $1 = a recipe: the clone program, then its fine-tuning program, compiled while the clone trains
  local c=$D/$1 C=${COUNT[$1]} T="--bc-weight 1 --bc-q-filter"
  saved $c-tune || python -m mjx_declutter.train $F $C $T --epochs 18 --compile-only --logdir $c-tune \
    > $c-tune-compile.log 2>&1 &
  S="--epochs 9" stage $c-clone $c-clone.log && wait && S="$T --epochs 18" stage $c-tune $c-tune.log --init-from $c-clone
}
mkdir -p $D
for k in ${RECIPES:-fine regions}; do
  [ -n "${COUNT[$k]}" ] || { echo "policies_gpu.sh: RECIPES: no recipe $k (${!COUNT[*]})"; exit 2; }
  timeout ${LIMIT:-540} bash -c "$(declare -f saved stage pipeline); $(declare -p F COUNT D); pipeline $k" &
done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
cp $R/card.txt $D/
(cd $D && tar -czf $R/policies.tgz card.txt *.log $(find . -name policy -type d -printf '%h/policy %h/metrics.jsonl '))
