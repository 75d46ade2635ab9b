# Issue 32 on one GPU, about 9 minutes: the learned counter trained on 256 training episodes per policy, then the
# tracking table of every camera-only count on 256 held-out multi scenes, HED at Table 7.3's first sizes. Carry
# .hedb (the HED weights). The training from the best count is a declutter_gpu.sh call, e.g.
#   FLAGS="--reward exp1 --count-source depth_regions --renderer egl" bash bench/gpu/declutter_gpu.sh
. bench/gpu/_env.sh
timeout ${LIMIT1:-200} python bench/train_counter.py --episodes ${EPISODES:-256} --out $R/counter.npz \
  > $R/counter.log 2>&1
timeout ${LIMIT2:-330} python bench/count_tracking.py --scenes ${SCENES:-256} --batch 128 \
  --counter $R/counter.npz --hed-sizes ${SIZES:-240x320 360x420 720x1080} --out $R/ct/ct > $R/ct.log 2>&1
# at most 8 files come back: the plots and logs travel as one archive
tar -czf $R/logs.tgz -C $R card.txt counter.log ct.log ct && rm -r $R/card.txt $R/counter.log $R/ct.log $R/ct
