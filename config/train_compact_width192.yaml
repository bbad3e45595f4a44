# The compact recipe (config/train_compact.yaml) with the paper's attention width: 192 channels
# per offset-attention block (768 concatenated) instead of 96, everything else the same. It
# measures what the narrower transformer costs from scratch under the same 60-minute CPU budget
# (issue 4: the cost of each size reduction; issue 9: the 60-minute target).
# Measured (session 10): from scratch, 60 minutes alone on the 2-core CPU, 5,766 steps; TO with
# noise on the 448 held-out pairs 5.48 / 2.43 deg mean / median, CG overlap precision 0.839,
# against 6.92 / 3.97 deg and 0.841 for train_compact.yaml (6,913 steps). 0.64 s per step
# against 0.58 s. See benchmarks/README.md.
# Since session 11 the packaged default checkpoint is trained with this config (MODEL_CARD.md),
# and since session 12 fine-tuned after it with config/train_compact_width192_finetune.yaml.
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
