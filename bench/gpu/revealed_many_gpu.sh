# Objects revealed (experiments/objects_revealed.py) of many policies on the same held-out scenes, in one call:
# the baselines (random, sweep, no-op) once, then every run folder under POL (a carried folder holding run logdirs
# at any depth, each with policy/ and metrics.jsonl, e.g. policies_gpu.sh's archive unpacked) with
# --baselines, each under LIMIT seconds (the baselines under BLIMIT). SCENES (default 512) at batch 256 of --scene-key KEY (default 20261216, session 13's 512 scenes).
# Each policy's folder comes back as one archive.
#   POL=.pol ONLY="rays-tune/seed0 depth-tune/seed0" bash bench/gpu/revealed_many_gpu.sh
. bench/gpu/_env.sh
O=$HOME/revealed
S="--scenes ${SCENES:-512} --batch 256 --scene-key ${KEY:-20261216}"
timeout ${BLIMIT:-300} python experiments/objects_revealed.py $S --policies random sweep noop --out $O/baselines \
  > $R/baselines.log 2>&1
for d in ${ONLY:-$(cd $POL && find . -name policy -type d -printf '%h\n' | sed 's#^\./##' | sort)}; do
  n=${d//\//-}  # rays-tune/seed0 -> rays-tune-seed0
  timeout ${LIMIT:-150} python experiments/objects_revealed.py $S --checkpoint $POL/$d --baselines $O/baselines \
    --out $O/$n > $R/$n.log 2>&1
done
mkdir -p $O && tar -czf $R/revealed.tgz -C $O . -C $R $(cd $R && ls *.log) card.txt
