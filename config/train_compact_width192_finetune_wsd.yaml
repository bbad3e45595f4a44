# A second fine-tuning cycle of the packaged 192-channel default (after
# config/train_compact_width192_finetune.yaml): --init-from the packaged weights, a 100-step
# warm-up to 2e-4 (half the first cycle's peak, whose first epoch at 4e-4 had already taken the
# validation error most of the way down), held flat (restart_first = epochs: the cosine hardly
# moves), then a linear decay to zero over the last half of --time-budget-min
# (train.final_decay_fraction), so the schedule ends when the session's budget does. Sizes and
# losses are those of train_compact_width192.yaml.
# Measured (session 13, 55 minutes, 2,610 steps): best validation epoch 4.52 deg (the packaged
# weights: 4.67), but on the 448 held-out pairs TO with noise 4.45 against 4.27 deg, so it was
# not shipped (MODEL_CARD.md).
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.0002
  warmup_steps: 100
  bf16: true
  restart_first: 600
  restart_mult: 1
  final_decay_fraction: 0.5
