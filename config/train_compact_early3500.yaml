# The compact recipe (config/train_compact.yaml) with a longer fewer-points phase: the first
# 3,500 steps (about 16 minutes) at 512 sampled points instead of 1,000. Measured against
# train_compact.yaml (session 8, issue 9): from scratch, 60 minutes each, the validation curve is
# ahead for the first half hour (8.49 deg after 28 minutes against 9.42 after 32) and level
# after it (7.89 against 7.98 at the last epoch); on the 448 held-out TO pairs with noise,
# 7.28 / 3.92 deg mean / median against 6.92 / 3.97 deg. So train_compact.yaml stays the default.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 96
loss:
  weight_similarity: 1.0
train:
  lr: 0.001
  warmup_steps: 200
  bf16: true
  early_num_points: 512
  early_steps: 3500
