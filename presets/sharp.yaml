# The most accurate recipe measured on the synthetic benchmark (docs/localisation.md, "The sharp
# recipe"): six cached target frames per training clip, the skip head (the 7x7 tokens upsampled
# with the 14x14 stage), batch 32, and the spatial cross-entropy term at 1.0. Full model, seeds
# 0-2: PCK@0.1 0.635 +- 0.012, PCK@0.05 0.338, ASSD 31.8 px, HD 64.1 px (the default: 0.413,
# 0.156, 49.3, 91.3); the four prompt/context ablations beyond the seed spread. About 4x the
# training time of the default and twice the video stores' size, so the default `dvc repro`
# does not use it.
#   affordtissue exp-preset sharp          # = dvc exp run -n sharp -S <each key below>
sampling.train_frames: 6
model.head: skip
train.batch_size: 32
loss.spatial_ce: 1.0
