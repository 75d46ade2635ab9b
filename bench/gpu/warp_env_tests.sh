# Issues 2 and 9 under Warp: multi at 4096 envs beside JAX and the C peer, dense and single, then the GPU agreement tests.
. bench/gpu/_env.sh
python -c "import warp, mujoco_warp; print(warp.__version__)" > $R/versions.txt 2>&1
timeout 280 python bench/env_throughput.py --impl warp jax --presets multi --num-envs 4096 --steps 20 --repeats 2 --out $R/env_multi_4096.json > $R/env_multi_4096.log 2>&1
timeout 160 python bench/env_throughput.py --impl warp --presets dense single --num-envs 4096 --steps 20 --repeats 2 --out $R/env_ds_4096.json > $R/env_ds_4096.log 2>&1
JAX_PLATFORMS=cuda timeout 100 python -m pytest -q -x -p no:cacheprovider tests/test_warp.py tests/test_render_mjx.py > $R/pytest_gpu.log 2>&1
