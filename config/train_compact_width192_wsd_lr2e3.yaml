# config/train_compact_width192_wsd.yaml with twice the peak learning rate: 2e-3 after the
# 200-step warm-up, then the same linear decay to zero over the last 25 % of the time budget
# (issue 9's learning-rate row; the 60-minute run is in benchmarks/README.md).
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.002
  warmup_steps: 200
  bf16: true
  early_num_points: 512
  early_steps: 1000
  final_decay_fraction: 0.25
