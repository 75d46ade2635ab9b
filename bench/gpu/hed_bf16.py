"""The HED weights at half size for the device machine, exact for the bfloat16 backbone.

The device machine has no network, and one call may carry at most 64 MiB. The float32 weight cache (59 MB) fits
beside nothing else, so it took a staging call of its own, and a call after it on the same warm machine.
Under `hed_dtype="bfloat16"` (the default, `PerceptionConfig`) `make_hed_fn` rounds the backbone convolutions
to bfloat16 anyway, so their bfloat16 bits are all the network uses: this packs those bits (uint16) and the
float32 side outputs into a 23 MB archive that travels with the wheels in one call. `unpack` writes them
back as the usual float32 cache, so a bfloat16 HED built from it equals one built from the full weights, bit
for bit (tests/test_hed.py). A float32 HED built from it is not exact: `meta/rounded` marks such a cache, and
`hed_flax.load_params` says so when it loads one.

    python bench/gpu/hed_bf16.py pack .hedb     # here, from the installed cache
    python bench/gpu/hed_bf16.py unpack .hedb   # there (bench/gpu/_env.sh does it), into $MJX_DECLUTTER_CACHE/hed
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import ml_dtypes
import numpy as np

from mjx_declutter import hed_flax

PACKED = "hed_bsds500_bf16.npz"


def rounded(layer: str) -> bool:
    """Whether make_hed_fn casts this layer to the backbone dtype (the VGG convolutions, not the side outputs)."""
    return layer.startswith("conv")


def pack(params: dict, path: Path) -> Path:
    flat = {}
    for name, layer in params["params"].items():
        for k, v in layer.items():
            flat[f"{name}/{k}"] = v.astype(ml_dtypes.bfloat16).view(np.uint16) if rounded(name) else v
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **flat)  # 23 MB: the carry beside the wheels and the tracked tree stays under 64 MiB
    return path


def unpack(path: Path) -> dict:
    """The packed archive as float32 parameters (the bfloat16 layers widened exactly)."""
    with np.load(path, allow_pickle=False) as z:
        return {"params": {name: {k: (z[f"{name}/{k}"].astype(np.uint32) << 16).view(np.float32)
                                  if rounded(name) else z[f"{name}/{k}"] for k in shapes}
                           for name, shapes in hed_flax.param_shapes().items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench/gpu/hed_bf16.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, what in (("pack", f"write DIR/{PACKED} from the float32 cache"),
                       ("unpack", f"write the float32 cache from DIR/{PACKED}")):
        a = sub.add_parser(name, help=what)
        a.add_argument("dir")
        a.add_argument("--cache-dir", default=None, help="the cache's folder (default as hed_flax's)")
    args = p.parse_args(argv)
    cache = Path(args.cache_dir).expanduser() if args.cache_dir else hed_flax.default_cache_dir()
    try:
        if args.command == "pack":
            out = pack(hed_flax.load_params(cache), Path(args.dir) / PACKED)
        else:
            out = cache / hed_flax.CACHE_FILE
            hed_flax._write_cache(unpack(Path(args.dir) / PACKED)["params"], out, rounded="bfloat16")
    except (OSError, KeyError, ValueError, hed_flax.WeightsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
