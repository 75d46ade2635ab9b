# Issue 5 on one GPU, about 8 minutes: a declutter policy on `multi` (JAX backend), time-capped, then objects
# revealed on 128 held-out scenes against random, sweep and no-op. Needs the HED weights staged first (a call
# carrying .hedw: `mkdir -p $HOME/.mjxd && cp -r .hedw/hed $HOME/.mjxd/`; bench/GPU_PLAN.md). FLAGS picks the
# reward and count source, e.g. FLAGS="--reward exp1 --count-source visible" bash bench/gpu/declutter_gpu.sh.
# RESUME=1 continues the run that an earlier call on the same warm machine left in LOGDIR (default $HOME/declutter;
# same FLAGS). INIT=DIR starts LOGDIR as a fine-tuning stage of the run in DIR (--init-from; FLAGS may change the
# loss and demo flags), e.g. INIT=$HOME/declutter LOGDIR=$HOME/finetune.
. bench/gpu/_env.sh
D=${LOGDIR:-$HOME/declutter}
# 512 envs x 10 cycles = 256k env steps and 400 updates an epoch, for MINUTES after the compile; killed by the
# timeout instead, the run keeps the checkpoint of its last whole epoch (tests/test_reliability.py's kill -9 case).
timeout ${LIMIT:-330} python -m mjx_declutter.train --preset multi --impl jax --num-envs 512 --n-cycles 10 \
  --epochs 100 --max-minutes ${MINUTES:-3} --perceived-episodes 2 $FLAGS --logdir $D --no-progress \
  ${RESUME:+--resume} ${INIT:+--init-from $INIT} > $R/train.log 2>&1
cp $D/metrics.jsonl $R/
timeout 150 python experiments/objects_revealed.py --checkpoint $D --scenes 128 --batch 128 \
  --out $R/revealed > $R/revealed.log 2>&1
# one rollout of the mean policy to look at: camera | HED map | contour overlay
timeout 90 python -m mjx_declutter.play --checkpoint $D --side-by-side --out $R/play.mp4 > $R/play.log 2>&1
# the policy alone (logdir/policy, under 1 MB): play.load_checkpoint and objects_revealed.py read it on another machine
tar -czf $R/policy.tgz -C $D policy metrics.jsonl
# at most 8 files come back: the logs travel as one archive
tar -czf $R/logs.tgz -C $R card.txt train.log revealed.log play.log && rm $R/card.txt $R/train.log $R/revealed.log $R/play.log
