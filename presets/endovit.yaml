# EndoViT (Batić et al., 2024): a ViT-B/16 pretrained with MAE on the Endo700k endoscopy images,
# as a frozen per-frame backbone through timm's vit_base_patch16_224 (one stage, stride 16: a
# 7x7 token grid at 112 px; input any clip.px, 224 px in pretraining).
#   hub: egeozsoy/EndoViT, file pytorch_model.bin   licence: see the model card (CC BY-NC-SA 4.0 there, unchecked)
# NOT verified here (no network): the repository's file name, its key names (timm's ViT names, MAE's
# decoder keys dropped by timm's checkpoint filter) and licence come from its model card and paper,
# and revision `main` must be pinned to a commit (`@<commit>` in the weights value) before a run
# counts. Offline, the run stops before any embedding naming `affordtissue fetch-weights --params
# params.yaml`, which fetches the file into the Hugging Face cache on a connected machine.
#   affordtissue exp-preset endovit
vision_encoder.name: timm-vit_base_patch16_224
vision_encoder.weights: {timm-vit_base_patch16_224: "hf://egeozsoy/EndoViT/pytorch_model.bin@main", pixels: none}
vision_encoder.stages: {timm-vit_base_patch16_224: [3], pixels: [0, 1]}
stores.video:
  timm-vit_base_patch16_224_clip: {encoder: timm-vit_base_patch16_224, context: clip}
  timm-vit_base_patch16_224_frame: {encoder: timm-vit_base_patch16_224, context: frame}
  pixels_clip: {encoder: pixels, context: clip}
ablations.base:
  decoder: adaln
  text_encoder.name: minilm
  vision_encoder.name: timm-vit_base_patch16_224
  vision_encoder.context: clip
  prompt.drop: []
  train.use_views: true
ablations.variants:
  full: {}
  cross_attn: {decoder: cross_attn}
  no_language: {text_encoder.name: none}
  no_previous_frames: {vision_encoder.context: frame}
  pixels_control: {vision_encoder.name: pixels}
