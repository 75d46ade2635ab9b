# Issue 30 item 3 on one GPU, about 9 minutes: experiment 3's grid (the four HER strategies x 5 seeds, 16 envs) as
# one `train --vary` program of 20 runs, against the four 5-seed programs one after another that the experiment
# scripts ran before --vary, in the same call (bench/declutter_throughput.py --vary: env steps/s, updates/s,
# compile and epoch end, each row over all 20 runs; a short epoch of 2 cycles and 100 updates, so that five
# compiles fit). Then exp3 itself as one program at the thesis's epoch per run (5 cycles of 16 x 50 steps, 2,000
# updates of 256) for what is left of the call.
#   LIMIT=540 bash bench/gpu/vary_gpu.sh
. bench/gpu/_env.sh
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.8}
python -c "import jax, mujoco, importlib.metadata as m; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'mjx', m.version('mujoco-mjx'), jax.devices())" > $R/versions.txt 2>&1
V=her=future,episode,random,final
S="--preset single --n-cycles 5 --n-batches 400 --hed-batch 32"
timeout ${BENCH_LIMIT:-330} python bench/declutter_throughput.py --num-envs-list 16 --runs-list 5 --paths loop \
  --vary $V --out $R/vary_exp3.json -- --preset single --n-cycles 2 --n-batches 100 --hed-batch 32 \
  > $R/vary_exp3.log 2>&1
left=$(( ${LIMIT:-540} - SECONDS - 20 ))
[ $left -gt 150 ] && timeout $left python experiments/exp3_her.py --seeds 5 --out $HOME/x/exp3_her -- --num-envs 16 \
  $S --epochs 100 --keep-checkpoints 1 --max-minutes $(( (left - 90) / 60 )) > $R/exp3_her.log 2>&1
(cd $HOME/x/exp3_her 2>/dev/null && find . -maxdepth 4 \( -name '*.csv' -o -name '*.png' -o -name '*.json' -o -name \
  metrics.jsonl \) -not -path '*/checkpoints/*' -print0 | tar --null -czf $R/exp3_her.tgz --transform "s#^\.#exp3_her#" -T -)
nvidia-smi --query-gpu=memory.used --format=csv,noheader >> $R/card.txt
