# Issue 32 (item 3) on one GPU, about 9 minutes: the CPU recipes of bench/RESULTS.md (sessions 11
# and 25) on the card, SEEDS seeds each: per recipe, a DAgger clone of the sweep for 9 epochs, then a fine-tuning
# stage (--init-from, Q-filter on, cloning weight 1) to epoch 18, with one count in its reward:
#   rays:  the ray-cast oracle (--ray-count 60, no perception loop), session 11's recipe;
#   depth: a depth-region count of the camera's depth image, every episode (--count-every episode), session 25's
#          recipe; DEPTH names the count source (default depth_regions_fine, the thresholds chosen in session 29;
#          depth_regions: session 25's).
# Each stage is one program of the SEEDS runs (`train --seeds`; the stage's run i starts from the clone's run of the
# same seed); the fine-tuning program compiles into the persistent cache (train --compile-only) while the clone
# trains: session 28's call ended during that compile (169 s). Session 27 ran each seed as a process of its own:
# 11 processes compiled for 160-180 s each at once and then took 60-93 s per 4,000-step epoch, reaching epoch 2-3
# of 9 in 440 s (bench/results/policies_gpu_h200_s27).
# (Session 28's call trained the push recipe beside them: it ships as `push`.) Only the policies come back (each run's
# policy/ and metrics.jsonl, one archive); evaluate them with experiments/objects_revealed.py --checkpoint DIR.
#   SEEDS=5 LIMIT=540 bash bench/gpu/policies_gpu.sh
. bench/gpu/_env.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.25}
D=$HOME/pol
F="--preset multi --impl jax --num-envs 16 --n-cycles 5 --reward exp1 --obs-time --demo-envs 4 --bc-weight 10 \
  --action-l2 0 --no-bc-q-filter --demo-fraction 0.25 --dagger --no-progress --keep-checkpoints 1 --keep-policies 1 \
  --seed 0 --seeds ${SEEDS:-5}"
declare -A COUNT=([rays]="--ray-count 60 --no-perceive" [depth]="--count-source ${DEPTH:-depth_regions_fine} --count-every episode --renderer egl")
pipeline() {  # $1 = rays | depth: the clone program, then its fine-tuning program, compiled while the clone trains
  local c=$D/$1 T="--bc-weight 1 --bc-q-filter --epochs 18"
  python -m mjx_declutter.train $F ${COUNT[$1]} $T --compile-only --logdir $c-tune > $c-tune-compile.log 2>&1 &
  python -m mjx_declutter.train $F ${COUNT[$1]} --epochs 9 --logdir $c-clone > $c-clone.log 2>&1 && wait &&
  python -m mjx_declutter.train $F ${COUNT[$1]} $T --init-from $c-clone --logdir $c-tune > $c-tune.log 2>&1
}
mkdir -p $D
for k in rays depth; do timeout ${LIMIT:-540} bash -c "$(declare -f pipeline); $(declare -p F COUNT D); pipeline $k" & done
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
cp $R/card.txt $D/
(cd $D && tar -czf $R/policies.tgz card.txt *.log $(find . -name policy -type d -printf '%h/policy %h/metrics.jsonl '))
