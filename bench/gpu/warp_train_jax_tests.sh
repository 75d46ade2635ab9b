# Issue 9 under Warp, part 2 (same warm machine as part 1): the JAX backend's training throughput at the same
# num_envs as Warp's, then the renderer tests on the GPU. About 4 minutes.
. bench/gpu/_env.sh
timeout 150 python bench/train_throughput.py --impl jax --task push --num-envs-list 256 1024 4096 --n-cycles 5 --repeats 1 --out $R/train_jax.json > $R/train_jax.log 2>&1
JAX_PLATFORMS=cuda timeout 100 python -m pytest -q -p no:cacheprovider tests/test_render_mjx.py > $R/pytest_render.log 2>&1
