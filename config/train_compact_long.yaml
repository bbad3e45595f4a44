# Compact ROPNet, fine-tuning schedule for one ~150-minute CPU session started from the packaged
# weights (--init-from): a 100-step warm-up to 5e-4, then cosine decay over 12 epochs (one period,
# stepped per epoch). Sizes and losses are those of train_compact_short.yaml.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 96
loss:
  weight_similarity: 1.0
train:
  lr: 0.0005
  warmup_steps: 100
  bf16: true
  restart_first: 12
  restart_mult: 1
