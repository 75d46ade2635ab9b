# Issue 2's JAX sweep at 1/64/256 envs on every preset, then issue 8's GPU determinism tolerance (about 6 minutes).
. bench/gpu/_env.sh
timeout 200 python bench/env_throughput.py --impl jax --presets single multi dense --num-envs 1 64 256 --steps 20 --repeats 1 --out $R/env_jax_sweep.json > $R/env_jax_sweep.log 2>&1
JAX_PLATFORMS=cuda timeout 170 python bench/determinism.py --workdir $R/det -- --impl jax --task push --num-envs 64 --epochs 3 --n-cycles 5 --no-progress > $R/det.log 2>&1
rm -rf $R/det/a/checkpoints $R/det/b/checkpoints
