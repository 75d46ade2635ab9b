# Issue 4 (push to 0.9, 2 kg box, 256 envs x 10 cycles x 200 batches) and issue 6 (the one-GPU scaling point).
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
timeout 320 python bench/push_to_success.py --num-envs 256 --n-cycles 10 --n-batches 200 --batch-size 4096 --max-minutes 4.2 --out $R/push > $R/push.log 2>&1
timeout 100 python bench/scaling.py --devices-list 1 --impl jax --task push --num-envs 1024 --n-cycles 10 --repeats 1 --out $R/scaling_1gpu.json > $R/scaling.log 2>&1
