"""The trained decoder: model families and safetensors checkpoints."""
