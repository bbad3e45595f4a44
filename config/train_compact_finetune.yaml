# Compact ROPNet, the third fine-tuning stage (session 3) started from the packaged weights
# (--init-from): a 100-step warm-up to 4e-4 (a lower peak than train_compact_long.yaml's 5e-4,
# because the weights being refined are already trained), then cosine decay over 13 epochs
# (one period, stepped per epoch; 13 x 640 steps of batch 8). Sizes and losses are those of
# train_compact_short.yaml.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 96
loss:
  weight_similarity: 1.0
train:
  lr: 0.0004
  warmup_steps: 100
  bf16: true
  epochs: 13
  restart_first: 13
  restart_mult: 1
