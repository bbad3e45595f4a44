# The training recipe of the packaged weights (ropnet_core/weights/ropnet_default.pt): a
# 192-channel compact ROPNet (16 PPF neighbours, local MLP 32-64-96) fine-tuned from the
# previous packaged weights with --init-from. A 100-step warm-up to 5e-4, held flat, then a
# linear decay to zero over the last half of --time-budget-min (train.final_decay_fraction).
# The model card names the command and budget that made the shipped file.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.0005
  warmup_steps: 100
  bf16: true
  restart_first: 600
  restart_mult: 1
  final_decay_fraction: 0.5
