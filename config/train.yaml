# The training recipe of the packaged weights (ropnet_core/weights/ropnet_default.pt): the
# compact ROPNet (16 PPF neighbours, local MLP 32-64-96, 192 attention channels) run in the
# target's canonical frame (model.frame), trained on pairs each put in a random world frame,
# 30 % of them view-based (what a camera sees) and the rest the paper's random-plane crops;
# the overlap loss weighted 0.5 (the paper: 0.1); three TFMR iterations at test time.
# Adam, a 50-step warm-up to 4e-4, held flat, then a linear decay to zero over the last half of
# --time-budget-min; fp32 (bf16: true is faster only where the CPU or GPU has native bf16).
# The model card names the commands, the starting weights and the budget of the shipped file.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
    iters_test: 3             # chosen on tuning pairs (the paper tests with 2)
  frame: canonical
loss:
  weight_similarity: 1.0
  weight_ol: 0.5
pairs:
  random_frame: true
  partiality: mixed
  view_fraction: 0.3
train:
  lr: 0.0004
  warmup_steps: 50
  bf16: false
  restart_first: 600
  restart_mult: 1
  final_decay_fraction: 0.5
