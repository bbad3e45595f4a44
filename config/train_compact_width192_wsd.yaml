# config/train_compact_width192.yaml with a final decay: the learning rate stays at 1e-3 (after
# the 200-step warm-up) for the first 75 % of the run and then falls linearly to zero over the
# last 25 % of the time budget (train.final_decay_fraction). Session 5's annealed hour
# (train_compact_60min.yaml, a cosine over the whole hour) lost to a constant rate because it
# gave up the high rate early; this keeps it until the last quarter (issue 9's 60-minute run).
# Measured (session 13): from scratch, 60 minutes alone on the 2-core CPU on a day it ran 1.6x
# slower (3,899 steps), TO with noise on the 448 held-out pairs 5.35 / 2.50 deg mean / median,
# CG overlap precision 0.843, against 5.48 / 2.43 deg after 5,766 steps without the decay
# (session 10). Session 16, on a faster day (6,339 steps): 5.13 / 2.35 deg, precision 0.844.
# Session 20, on a fast day with session 19's faster feature matching (6,999 steps): 4.997 /
# 2.04 deg, precision 0.846, the 60-minute targets met (the mean by 0.003 deg).
# See benchmarks/README.md.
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
  final_decay_fraction: 0.25
