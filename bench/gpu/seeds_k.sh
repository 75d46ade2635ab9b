# Issue 30 item 3 on the GPU: K learners of 16 envs in one program (train --seeds K) against one 16-env run, at the
# HER reference's epoch (50 cycles of one 50-step episode per env, 40 updates of 256). About 5 minutes.
. bench/gpu/_env.sh
python -c "import jax, mujoco, importlib.metadata as m; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'mjx', m.version('mujoco-mjx'), jax.devices())" > $R/versions.txt 2>&1
timeout 330 python bench/train_throughput.py --task push --num-envs-list 16 --runs-list 1 8 32 --repeats 2 \
  --out $R/runs_push16.json > $R/runs_push16.log 2>&1
# the train command itself: 8 seeds of push in one program, 3 epochs, logs per seed
timeout 150 python -m mjx_declutter.train --no-progress --task push --num-envs 16 --seeds 8 --epochs 3 \
  --logdir $R/push_seeds8 > $R/push_seeds8.log 2>&1
rm -rf $R/push_seeds8/*/checkpoints $R/push_seeds8/*/policy  # the logs come back, not the states
