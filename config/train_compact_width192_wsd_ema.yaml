# config/train_compact_width192_wsd.yaml with a moving average of the weights (issue 9, not in
# the paper): train.ema_decay 0.998 (an average over about the last 500 steps) is validated
# beside the weights at every epoch (ema_* columns of val_log.csv) and written as last_ema.pt.
# The average never feeds back into training, so the weights (last.pt) follow exactly the run
# of config/train_compact_width192_wsd.yaml with the same seed.
# Measured (session 18): 60 minutes from scratch alone, 6,045 steps; on the 448 held-out pairs
# (TO, noise) the weights 5.15 / 2.44 deg and the average 5.17 / 2.38 deg mean / median. The
# average leads by 0.3-1.0 deg while the rate is flat; the final decay catches it up. See
# benchmarks/README.md.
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
  ema_decay: 0.998
