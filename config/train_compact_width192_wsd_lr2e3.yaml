# config/train_compact_width192_wsd.yaml with twice the peak learning rate: 2e-3 after the
# 200-step warm-up, then the same linear decay to zero over the last 25 % of the time budget
# (issue 9's learning-rate row). Measured (session 17, a four-minute probe on the batches of
# session 16's 1e-3 hour, benchmarks/loss_windows.py): the training loss is behind in every
# window after the warm-up (4.18 against 3.87 at steps 501-599), so it was not given the hour.
# See benchmarks/README.md.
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
