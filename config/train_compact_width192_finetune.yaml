# Fine-tuning the packaged 192-channel default (config/train_compact_width192.yaml, whose run
# kept lr near 1e-3 for all ten epochs it had time for): a fresh cycle with --init-from, a
# 100-step warm-up to 4e-4, then cosine decay to about 1e-5 over 8 epochs (one period, stepped
# per epoch; 8 x 640 steps of batch 8), all at 717 points. Sizes and losses are those of
# train_compact_width192.yaml; the 96-channel default's two such cycles (MODEL_CARD.md,
# runs v4 and v5) each lowered the validation error by 6-12 %.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.0004
  warmup_steps: 100
  bf16: true
  epochs: 8
  restart_first: 8
  restart_mult: 1
