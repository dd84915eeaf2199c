# CholecT50 (real surgery): frame folders at 1 fps with triplet labels, read by the import stage
# (importer.cholect50 in params.yaml holds its settings). One experiment:
#   affordtissue exp-preset cholect50 -S data.input=<labels> -S data.root=<videos> \
#       -S '++importer.cholect50.splits={VID68: train, VID70: val, VID73: test}'
# (without splits, the split params assign the videos).
# The public snapshot keeps only labelled frames: gaps in the folders are held (the last earlier
# frame stands in; the count is recorded per sample). At 1 fps the stride counts seconds.
data.source: cholect50
data.input: data/cholect50/labels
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
# The vision encoder: EfficientNet-Lite0 with its installed ImageNet weights, every context frame
# at 224 px, its stride-16 and stride-32 stages (14x14 and 7x7, the decoder's grids); chosen with
# the decoder settings below on the development videos' leave-one-video-out folds (docs/real-data.md).
vision_encoder.name: efficientnet_lite0
vision_encoder.stages.efficientnet_lite0: [3, 4]
stores.video:                  # the default's stores: this encoder's and the ablation matrix's
  efficientnet_lite0_clip: {encoder: efficientnet_lite0, context: clip}
  efficientnet_lite0_frame: {encoder: efficientnet_lite0, context: frame}
  swin3d_t_clip: {encoder: swin3d_t, context: clip}
  pixels_clip: {encoder: pixels, context: clip}
clip.px: [224, 224]
# The decoder on a few hundred real samples: 40 epochs at batch 16, the skip head and the spatial
# cross-entropy term.
train.epochs: 40
train.batch_size: 16
model.head: skip
loss.spatial_ce: 1.0
# The ablation matrix at 224 px: swin3d_t's stride-16 and stride-32 stages give the same 7x7 token
# grid, and the pixels control (no stride-32 stage) keeps its 14x14 grid at model.patch 4, so every
# variant's decoder outputs targets.px (config.check_token_grid).
vision_encoder.stages.swin3d_t: [3, 4]
ablations.variants.pixels_control: {vision_encoder.name: pixels, model.patch: 4}
# `affordtissue lovo` chooses per outer fold between training on pre-onset samples only and adding
# the concurrent-action samples (every labelled tip box during an action), by inner
# leave-one-video-out on that fold's training videos (docs/real-data.md). Over all three
# development videos pre-onset training scored higher, so the pipeline preset trains without them.
importer.concurrent: false
lovo.recipes:
  pre_onset: {importer.concurrent: false}
  concurrent: {importer.concurrent: true}
