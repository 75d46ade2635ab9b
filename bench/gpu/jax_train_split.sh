# Issue 4's training throughput at 64/256/1024 envs and the rollout/update split (--n-batches 1), about 5 minutes on
# an H100. (The GPU determinism run this call used to start with is measured: jax_sweep_det.sh, session 6.)
. bench/gpu/_env.sh
timeout 200 python bench/train_throughput.py --impl jax --task push --num-envs-list 64 256 1024 --n-cycles 5 --repeats 1 --out $R/train_jax.json > $R/train_jax.log 2>&1
timeout 120 python bench/train_throughput.py --impl jax --task push --num-envs-list 256 --n-cycles 5 --n-batches 1 --repeats 1 --out $R/train_jax_nb1.json > $R/train_jax_nb1.log 2>&1
