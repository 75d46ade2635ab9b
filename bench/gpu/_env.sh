# Sourced first by every bench/gpu script (run from the repository root on the device): the output folder $R, the
# persistent compile cache (a second process on a warm machine skips most compiles), the HED weights (unpacked
# from a carried .hedb, bench/gpu/hed_bf16.py, or staged by an earlier call: bench/GPU_PLAN.md) and the card's name.
R=$OUT/r; mkdir -p $R
export JAX_COMPILATION_CACHE_DIR=$HOME/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
export MJX_DECLUTTER_CACHE=${MJX_DECLUTTER_CACHE:-$HOME/.mjxd}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $R/card.txt
for d in .hedb ../.hedb; do
  [ -f $d/hed_bsds500_bf16.npz ] && [ ! -f $MJX_DECLUTTER_CACHE/hed/hed_bsds500_flax.npz ] \
    && python bench/gpu/hed_bf16.py unpack $d > $R/hed_unpack.txt 2>&1
done
:
