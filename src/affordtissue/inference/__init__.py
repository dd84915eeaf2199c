"""After training: the predictor, prediction outputs and the safety monitor."""
