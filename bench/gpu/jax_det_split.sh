# Issue 8's GPU determinism tolerance and issue 4's rollout/update split (about 6 minutes on an H100).
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
JAX_PLATFORMS=cuda timeout 170 python bench/determinism.py --workdir $R/det -- --impl jax --task push --num-envs 64 --epochs 3 --n-cycles 5 --no-progress > $R/det.log 2>&1
rm -rf $R/det/a/checkpoints $R/det/b/checkpoints
timeout 200 python bench/train_throughput.py --impl jax --task push --num-envs-list 64 256 1024 --n-cycles 5 --repeats 1 --out $R/train_jax.json > $R/train_jax.log 2>&1
timeout 120 python bench/train_throughput.py --impl jax --task push --num-envs-list 256 --n-cycles 5 --n-batches 1 --repeats 1 --out $R/train_jax_nb1.json > $R/train_jax_nb1.log 2>&1
