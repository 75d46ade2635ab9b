# Issues 31 (item 6) and 32 (item 3) on one GPU, about 9 minutes: the CPU recipes of bench/RESULTS.md (sessions 11
# and 25) run on the card, SEEDS seeds each, side by side: at 16 envs a run is launch-bound, so ten of them share
# the card about as fast as one runs alone. Each seed is a DAgger clone of the sweep for 9 epochs, then a
# fine-tuning stage (--init-from, Q-filter on, cloning weight 1) to epoch 18, with one count in its reward:
#   rays:  the ray-cast oracle (--ray-count 60, no perception loop), session 11's recipe;
#   depth: the depth-region count of the camera's depth image, every episode (--count-every episode), session 25's.
# Beside them the push recipe (--recipe push, FetchPush semantics). Only the policies come back (logdir/policy and
# metrics.jsonl of each stage, one archive); evaluate them with experiments/objects_revealed.py --checkpoint DIR.
#   SEEDS=5 LIMIT=540 bash bench/gpu/policies_gpu.sh
. bench/gpu/_env.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.06}
D=$HOME/pol
F="--preset multi --impl jax --num-envs 16 --n-cycles 5 --reward exp1 --obs-time --demo-envs 4 --bc-weight 10 \
  --action-l2 0 --no-bc-q-filter --demo-fraction 0.25 --dagger --no-progress --keep-checkpoints 1 --keep-policies 1"
declare -A COUNT=([rays]="--ray-count 60 --no-perceive" [depth]="--count-source depth_regions --count-every episode --renderer egl")
pipeline() {  # $1 = rays | depth, $2 = seed: the clone, then its fine-tuning stage
  local c=$D/$1-s$2
  python -m mjx_declutter.train $F ${COUNT[$1]} --seed $2 --epochs 9 --logdir $c-clone > $c-clone.log 2>&1 &&
  python -m mjx_declutter.train $F ${COUNT[$1]} --seed $2 --bc-weight 1 --bc-q-filter --epochs 18 \
    --init-from $c-clone --logdir $c-tune > $c-tune.log 2>&1
}
mkdir -p $D
for s in $(seq 0 $((${SEEDS:-5} - 1))); do
  for k in rays depth; do timeout ${LIMIT:-540} bash -c "$(declare -f pipeline); $(declare -p F COUNT D); pipeline $k $s" & done
done
XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 timeout ${LIMIT:-540} python -m mjx_declutter.train --recipe push --epochs 15 \
  --no-progress --keep-checkpoints 1 --keep-policies 1 --logdir $D/push > $D/push.log 2>&1 &
wait
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
cp $R/card.txt $D/
(cd $D && find . -maxdepth 1 -name '*.log' > logs.txt && \
  tar -czf $R/policies.tgz card.txt *.log $(for d in */; do [ -d $d/policy ] && echo ${d%/}/policy ${d%/}/metrics.jsonl; done))
