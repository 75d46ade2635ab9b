# Issue 2's JAX sweep of multi and dense at 1/64/256 envs, with the C peer (about 5 minutes on an H100). One
# process per preset, so a timeout in dense keeps multi's rows.
. bench/gpu/_env.sh
timeout 170 python bench/env_throughput.py --impl jax --presets multi --num-envs 1 64 256 --steps 20 --repeats 1 --out $R/env_jax_multi.json > $R/env_jax_multi.log 2>&1
timeout 170 python bench/env_throughput.py --impl jax --presets dense --num-envs 1 64 256 --steps 20 --repeats 1 --out $R/env_jax_dense.json > $R/env_jax_dense.log 2>&1
