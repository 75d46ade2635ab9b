# Issue 5 on one GPU, about 9 minutes, no HED staging: a clone of the sweep on `multi` (JAX backend, ray-cast
# counts, no perception loop), then a fine-tuning stage of it (--init-from) with the Q-filter back on and a
# smaller cloning weight. Only the policies come back (logdir/policy, under 1 MB each): evaluate them on any
# machine with experiments/objects_revealed.py --checkpoint DIR (docs/reliability.md, "The policy alone").
# CLONE and TUNE override the two stages' learner flags; MIN1/MIN2 are their --max-minutes.
. bench/gpu/_env.sh
C="--preset multi --impl jax --num-envs 512 --n-cycles 10 --epochs 100 --batch-size 1024 --no-progress \
  --ray-count 60 --reward exp1 --obs-time --no-perceive"
CLONE=${CLONE:-"--demo-envs 64 --demo-fraction 0.25 --bc-weight 10 --no-bc-q-filter --action-l2 0 --dagger"}
TUNE=${TUNE:-"--bc-weight 1 --bc-q-filter"}
timeout ${LIMIT1:-340} python -m mjx_declutter.train $C $CLONE --max-minutes ${MIN1:-4} --logdir $HOME/clone \
  > $R/clone.log 2>&1
timeout ${LIMIT2:-220} python -m mjx_declutter.train $C $CLONE $TUNE --max-minutes ${MIN2:-2} \
  --init-from $HOME/clone --logdir $HOME/tune > $R/tune.log 2>&1
for d in clone tune; do  # the policy and the log of each stage, one archive each (at most 8 files come back)
  [ -d $HOME/$d/policy ] && tar -czf $R/$d.tgz -C $HOME/$d policy metrics.jsonl
done
tar -czf $R/logs.tgz -C $R card.txt clone.log tune.log && rm $R/card.txt $R/clone.log $R/tune.log
