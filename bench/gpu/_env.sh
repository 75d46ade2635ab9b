# Sourced first by every bench/gpu script (run from the repository root on the device): the output folder $R, the
# persistent compile cache (a second process on a warm machine skips most compiles), the staged HED weights
# (bench/GPU_PLAN.md) and the card's name.
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
export MJX_DECLUTTER_CACHE=${MJX_DECLUTTER_CACHE:-$HOME/.mjxd}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
