# Compact ROPNet with a short schedule: cosine decay over 3 epochs (restarts every 3, factor 1)
# and a 100-step warm-up. The second phase of the packaged checkpoint used exactly this file
# (see ropnet_core/weights/MODEL_CARD.md).
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 96
loss:
  weight_similarity: 1.0
train:
  lr: 0.001
  warmup_steps: 100
  bf16: true
  restart_first: 3
  restart_mult: 1
