# Compact ROPNet for CPU training (issue: make ROPNet learn on a CPU).
# Architecture as in the paper; sizes reduced where the card says, plus the sample-efficiency
# choices measured in the ablation (dense similarity supervision, lr 1e-3 with warm-up, and
# fewer points early: the first 1,000 steps at 512 sampled points, about twice as fast; in
# session 3's 15-minute ablation rows this gave 10.05 deg mean against 11.50 without).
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
  early_steps: 1000
