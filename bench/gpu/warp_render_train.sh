# Issue 9 under Warp (run after the .wA staging call, or on a machine that already has Warp): the two renderers
# at 64 and 4096 envs, then training throughput against num_envs for both backends, then the renderer tests.
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
timeout 200 python bench/render_throughput.py --num-envs 64 4096 --out $R/render.json > $R/render.log 2>&1
for impl in warp jax; do
  timeout 150 python bench/train_throughput.py --impl $impl --task push --num-envs-list 256 1024 4096 --n-cycles 5 --repeats 1 --out $R/train_$impl.json > $R/train_$impl.log 2>&1
done
JAX_PLATFORMS=cuda timeout 100 python -m pytest -q -p no:cacheprovider tests/test_render_mjx.py > $R/pytest_render.log 2>&1
