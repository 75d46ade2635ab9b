# Issue 5 on one GPU, about 8 minutes: a declutter policy on `multi` (JAX backend), time-capped, then objects
# revealed on 128 held-out scenes against random, sweep and no-op. Needs the HED weights staged first (a call
# carrying .hedw: `mkdir -p $HOME/.mjxd && cp -r .hedw/hed $HOME/.mjxd/`; bench/GPU_PLAN.md). FLAGS picks the
# reward and count source, e.g. FLAGS="--reward exp1 --count-source visible" bash bench/gpu/declutter_gpu.sh.
# RESUME=1 continues the run that an earlier call on the same warm machine left in $HOME/declutter (same FLAGS).
. bench/gpu/_env.sh
# 512 envs x 10 cycles = 256k env steps and 400 updates an epoch, for MINUTES after the compile; killed by the
# timeout instead, the run keeps the checkpoint of its last whole epoch (tests/test_reliability.py's kill -9 case).
timeout ${LIMIT:-330} python -m mjx_declutter.train --preset multi --impl jax --num-envs 512 --n-cycles 10 \
  --epochs 100 --max-minutes ${MINUTES:-3} --perceived-episodes 2 $FLAGS --logdir $HOME/declutter --no-progress \
  ${RESUME:+--resume} > $R/train.log 2>&1
cp $HOME/declutter/metrics.jsonl $R/
timeout 150 python experiments/objects_revealed.py --checkpoint $HOME/declutter --scenes 128 --batch 128 \
  --out $R/revealed > $R/revealed.log 2>&1
# one rollout of the mean policy to look at: camera | HED map | contour overlay
timeout 90 python -m mjx_declutter.play --checkpoint $HOME/declutter --side-by-side --out $R/play.mp4 > $R/play.log 2>&1
# at most 8 files come back: the logs travel as one archive
tar -czf $R/logs.tgz -C $R card.txt train.log revealed.log play.log && rm $R/card.txt $R/train.log $R/revealed.log $R/play.log
