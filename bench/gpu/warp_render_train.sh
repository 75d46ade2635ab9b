# Issue 9 under Warp, part 1 (after the .wA staging call, or on a machine that already has Warp): the two
# renderers at 64 and 4096 envs, then Warp's training throughput against num_envs. About 6 minutes.
. bench/gpu/_env.sh
timeout 200 python bench/render_throughput.py --num-envs 64 4096 --out $R/render.json > $R/render.log 2>&1
timeout 150 python bench/train_throughput.py --impl warp --task push --num-envs-list 256 1024 4096 --n-cycles 5 --repeats 1 --out $R/train_warp.json > $R/train_warp.log 2>&1
