# DINOv2 ViT-S/14 (Oquab et al., 2023) through transformers, a general-purpose image backbone to
# compare the surgical ones against: every context frame at clip.px (DINOv2 interpolates its
# position table), its 8x8 patch grid at 112 px resized to the stride-16 7x7 grid (the store's
# `input` attribute says so); one stage.
#   hub: facebook/dinov2-small   licence: Apache-2.0   pretraining input: 224 px (patch 14)
# Revision `main` must be pinned to a commit (hub@<commit>) before a run counts; the store records
# the commit it resolved to. Offline without the snapshot in the Hugging Face cache the run stops
# before any embedding naming `affordtissue fetch-weights --params params.yaml`.
#   affordtissue exp-preset dinov2
vision_encoder.name: hf-facebook--dinov2-small
vision_encoder.weights: {hf-facebook--dinov2-small: hub@main, pixels: none}
vision_encoder.stages: {hf-facebook--dinov2-small: [3], pixels: [0, 1]}
stores.video:
  hf-facebook--dinov2-small_clip: {encoder: hf-facebook--dinov2-small, context: clip}
  hf-facebook--dinov2-small_frame: {encoder: hf-facebook--dinov2-small, context: frame}
  pixels_clip: {encoder: pixels, context: clip}
ablations.base:
  decoder: adaln
  text_encoder.name: minilm
  vision_encoder.name: hf-facebook--dinov2-small
  vision_encoder.context: clip
  prompt.drop: []
  train.use_views: true
ablations.variants:
  full: {}
  no_language: {text_encoder.name: none}
  no_previous_frames: {vision_encoder.context: frame}
  pixels_control: {vision_encoder.name: pixels}
