# Issue 4: push to 0.9 on the fixed scene with the reference's update and target cadence (192 envs x 10 cycles =
# 96k env steps and 2000 updates of 4096 per epoch, a target update every 40). About 6 minutes on an H100.
. bench/gpu/_env.sh
timeout 330 python bench/push_to_success.py --impl jax --num-envs 192 --n-cycles 10 --n-batches 200 --target-every 40 --batch-size 4096 --max-minutes 4.4 --out $R/push > $R/push.log 2>&1
