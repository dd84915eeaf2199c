# The sharpest recipe on the synthetic benchmark: six cached target frames per training clip, the
# skip head (the 7x7 tokens upsampled with the 14x14 stage), batch 32, and the spatial
# cross-entropy term at 1.0. It costs several times the default's training and twice the video
# stores, so the default `dvc repro` does not use it (docs/localisation.md, "The sharp recipe").
#   affordtissue exp-preset sharp          # = dvc exp run -n sharp -S <each key below>
sampling.train_frames: 6
model.head: skip
train.batch_size: 32
loss.spatial_ce: 1.0
train.epochs: 24                 # the schedule it was measured with (the default trains 12)
