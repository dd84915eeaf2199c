# VideoMAE ViT-B (Tong et al., 2022), Kinetics-400 self-supervised, through transformers: a video
# backbone by hub id. Its position table is fixed at 16 frames of 224x224, so the clip's frames are
# resampled to 16 (nearest, the target frame last) and resized to 224 px; the 14x14 patch grid is
# resized to the stride-16 grid of clip.px (7x7 at 112 px). One stage; a GPU makes it affordable.
#   hub: MCG-NJU/videomae-base   licence: CC BY-NC 4.0   input: 16 frames x 224 px (tubelet 2, patch 16)
# Revision `main` must be pinned to a commit (hub@<commit>) before a run counts. Offline without
# the snapshot the run stops before any embedding naming `affordtissue fetch-weights --params params.yaml`.
#   affordtissue exp-preset videomae
vision_encoder.name: hf-MCG-NJU--videomae-base
vision_encoder.weights: {hf-MCG-NJU--videomae-base: hub@main, pixels: none}
vision_encoder.stages: {hf-MCG-NJU--videomae-base: [3], pixels: [0, 1]}
stores.video:
  hf-MCG-NJU--videomae-base_clip: {encoder: hf-MCG-NJU--videomae-base, context: clip}
  pixels_clip: {encoder: pixels, context: clip}
ablations.base:
  decoder: adaln
  text_encoder.name: minilm
  vision_encoder.name: hf-MCG-NJU--videomae-base
  vision_encoder.context: clip
  prompt.drop: []
  train.use_views: true
ablations.variants:
  full: {}
  no_language: {text_encoder.name: none}
  pixels_control: {vision_encoder.name: pixels}
