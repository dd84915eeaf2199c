# The most accurate recipe measured on the synthetic benchmark (docs/training.md, "The sharp
# recipe"): six cached target frames per training clip, the skip head (the 7x7 tokens upsampled
# with the 14x14 stage), batch 32. Full model, seeds 0-2: PCK@0.1 0.575 +- 0.023, PCK@0.05 0.311,
# ASSD 38.0 px, HD 67.3 px (the default: 0.413, 0.156, 49.3, 91.3). About 4x the training time of
# the default and twice the video stores' size, so the default `dvc repro` does not use it.
#   affordtissue exp-preset sharp          # = dvc exp run -n sharp -S <each key below>
sampling.train_frames: 6
model.head: skip
train.batch_size: 32
