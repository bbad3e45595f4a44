# config/train_compact_width192_wsd.yaml with a moving average of the weights (issue 9, not in
# the paper): train.ema_decay 0.998 (an average over about the last 500 steps) is validated
# beside the weights at every epoch (ema_* columns of val_log.csv) and written as last_ema.pt.
# The average never feeds back into training, so the weights (last.pt) follow exactly the run
# of config/train_compact_width192_wsd.yaml with the same seed.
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
