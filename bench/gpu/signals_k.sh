# Issue 33 item 1 on the GPU: the epoch now runs as compiled calls of --cycles-per-call cycles (default 1), so
# that SIGINT/SIGTERM are honoured at a cycle boundary. What that costs in throughput, K = 1 against one call an
# epoch, and that the push recipe still trains at K = 1 (README: 0.93 success in 1.25M env steps). About 8.5 minutes.
. bench/gpu/_env.sh
python -c "import jax, mujoco, importlib.metadata as m; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'mjx', m.version('mujoco-mjx'), jax.devices())" > $R/versions.txt 2>&1
T="python -m mjx_declutter.train --no-progress"
# 1. the push recipe at the default K = 1 (192 envs x 10 cycles of 200 updates of 4096)
timeout 190 $T --recipe push --epochs 16 --max-minutes 2 --logdir $R/push_k1 > $R/push_k1.log 2>&1
# 2. the same recipe, one call an epoch (10 + 1 cycles)
timeout 110 $T --recipe push --epochs 3 --cycles-per-call 11 --logdir $R/push_k11 > $R/push_k11.log 2>&1
# 3. short cycles, where a dispatch a cycle weighs most: reach at 16 envs (50 + 1 cycles of 40 updates of 256)
for K in 1 51; do
  timeout 80 $T --task reach --num-envs 16 --epochs 4 --cycles-per-call $K --logdir $R/reach_k$K > $R/reach_k$K.log 2>&1
done
# 4. a SIGINT on the GPU, 20 s into the run (while compiling or in epoch 1's cycles): one line and status 130
$T --task reach --num-envs 16 --epochs 4 --logdir $R/reach_sig > $R/reach_sig.log 2>&1 &
P=$!; sleep 20; kill -INT $P; (sleep 40; kill -9 $P 2>/dev/null) & wait $P; echo "status $?" >> $R/reach_sig.log
