# Issue 4 (push to 0.9, 2 kg box, 256 envs x 10 cycles x 200 batches) (issue 6, the one-GPU scaling point, was measured in session 5).
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
timeout 320 python bench/push_to_success.py --num-envs 256 --n-cycles 10 --n-batches 200 --batch-size 4096 --max-minutes 4.2 --out $R/push > $R/push.log 2>&1
