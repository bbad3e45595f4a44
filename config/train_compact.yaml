# Compact ROPNet for CPU training (issue: make ROPNet learn on a CPU).
# Architecture as in the paper; sizes reduced where the card says, plus the sample-efficiency
# choices measured in the ablation (dense similarity supervision, lr 1e-3 with warm-up).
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
