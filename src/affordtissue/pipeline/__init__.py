"""The stages' logic: decode, embed, train, evaluate, ablate, leave-one-video-out."""
