# CholecT50 (real surgery): frame folders at 1 fps with triplet labels, imported into a manifest by
#   affordtissue import-cholect50 --labels <labels> --frames-root <videos> \
#       --out data/cholect50/manifest.csv --anticipation-s 5 --split VID68=train VID70=val VID73=test
# then one experiment:
#   affordtissue exp-preset cholect50 -S data.root=<videos>
# The public snapshot keeps only labelled frames: gaps in the folders are held (the last earlier
# frame stands in; the count is recorded per sample). At 1 fps the stride counts seconds.
data.source: manifest
data.manifest: data/cholect50/manifest.csv
data.root: data/cholect50/videos
decode.missing_frames: hold
clip.frames: 8
clip.stride: 1
sampling.train_frames: 4
sampling.val_frames: 4
sampling.eval_frames: 4
sampling.min_pre_action: 3
sampling.on_short: skip
# Real frames are wider than the synthetic 426x240: the Gaussian's floor stays a small share of them.
targets.sigma_min_px: 24.0
# Two training videos per leave-one-video-out fold overfit the default 24 epochs: 8 gave pooled
# PCK@0.1 0.236 against 0.154 (4: 0.176, 12: 0.208), chosen on the development folds (docs/real-data.md).
train.epochs: 8
