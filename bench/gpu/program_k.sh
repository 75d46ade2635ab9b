# Issue 30 items 1, 3 and 5 on the GPU (call B; call A is seeds_k.sh): the declutter job at 1024 envs, today's
# epoch-end loop against every episode measured inside the compiled epoch, against no perception; 2 epochs each
# of the declutter-gpu recipe's shape (10 cycles). JAX physics, EGL render (through one callback in the program).
. bench/gpu/_env.sh
python -c "import jax, mujoco, importlib.metadata as m; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'mjx', m.version('mujoco-mjx'), jax.devices())" > $R/versions.txt 2>&1
timeout 520 python bench/declutter_throughput.py --num-envs-list 1024 --runs-list 1 --paths none loop program \
  --epochs 2 --out $R/declutter_1024.json -- --preset multi --n-cycles 10 > $R/declutter_1024.log 2>&1
