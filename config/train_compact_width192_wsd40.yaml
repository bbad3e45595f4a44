# config/train_compact_width192_wsd.yaml with a longer final decay: 1e-3 (after the 200-step
# warm-up) for the first 60 % of the time budget, then linearly down to zero over the last 40 %
# (train.final_decay_fraction 0.4 instead of 0.25). In session 16's 25 % hour most of the gain
# came in the decay (validation 6.65 deg after 33 minutes of steps, 5.85 after 52); this asks
# whether a longer decay gains more than the high-rate minutes it gives up (issue 9's hour).
# Measured (session 16, the run beside the 25 % one): 5.15 / 2.44 deg on the 448 held-out pairs
# (6,098 steps) against 5.13 / 2.35 deg: no gain. See benchmarks/README.md.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.001
  warmup_steps: 200
  bf16: true
  early_num_points: 512
  early_steps: 1000
  final_decay_fraction: 0.4
