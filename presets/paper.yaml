# The AffordTissue paper's own setup (docs/design.md section 1), as `dvc exp run -S` overrides of
# params.yaml: SigLIP 2 so400m text encoder, Kinetics-400 Video Swin, 32 frames at stride 8 (10.6 s
# at 25 fps), 224x224, lr 1e-4, 100 epochs; the ablation matrix on the same base, the BERT-based
# text encoder row trained for real.
#   affordtissue exp-preset paper          # = dvc exp run -n paper -S <each key below>
# Needs the weights: a connected machine fetches them (`affordtissue fetch-weights` after the
# preset is applied, or on first use); a GPU makes the 224 px, 32-frame clips affordable.
text_encoder.name: siglip2
text_encoder.siglip2_model: google/siglip2-so400m-patch14-384
vision_encoder.name: swin3d_t
vision_encoder.weights: {swin3d_t: KINETICS400_V1, r3d_18: KINETICS400_V1, pixels: none}
vision_encoder.amp: auto
clip.frames: 32
clip.stride: 8
clip.px: [224, 224]
# At 224 px the coarse token grid is 14x14 (swin3d_t stage 3, r3d_18 layer 4): 4 output pixels per
# token keep the 56x56 heatmap of targets.px.
model.patch: 4
model.head: linear               # DiT's per-token unpatchify, as the paper
train.lr: 1.0e-4
# The paper trains on pre-onset frames only: no concurrent-action samples.
importer.concurrent: false
# The paper's loss: BCE + soft IoU, without the spatial cross-entropy this benchmark adds.
loss.spatial_ce: 0.0
train.epochs: 100
train.amp: auto
# The video stores the matrix reads (each its own embed_video stage).
stores.video:
  swin3d_t_clip: {encoder: swin3d_t, context: clip}
  swin3d_t_frame: {encoder: swin3d_t, context: frame}
  r3d_18_clip: {encoder: r3d_18, context: clip}
  pixels_clip: {encoder: pixels, context: clip}
ablations.base:
  decoder: adaln
  text_encoder.name: siglip2
  vision_encoder.name: swin3d_t
  vision_encoder.context: clip
  prompt.drop: []
  train.use_views: true
ablations.variants:
  full: {}
  text_minilm: {text_encoder.name: minilm}
  vision_r3d_18: {vision_encoder.name: r3d_18}
  cross_attn: {decoder: cross_attn}
  no_language: {text_encoder.name: none}
  no_augmentation: {train.use_views: false}
  no_action: {prompt.drop: [action]}
  no_previous_frames: {vision_encoder.context: frame}
  no_tool: {prompt.drop: [tool]}
  pixels_control: {vision_encoder.name: pixels}
