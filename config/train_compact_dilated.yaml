# The compact recipe (config/train_compact.yaml) with dilated PPF neighbourhoods: every 4th of
# the 64 nearest points within the 0.3 radius instead of the 16 nearest, so that 16 neighbours
# reach about as far as the paper's 64 (the 16th nearest lies about 0.15 away at 717 points).
# Measured against train_compact.yaml (session 8, issue 9): from scratch, 60 minutes each, TO
# with noise on the 448 held-out pairs, 7.50 / 3.91 deg mean / median against 6.92 / 3.97 deg,
# and the per-epoch validation curves within noise of each other; so the plain 16 nearest stay
# the default.
model:
  tfmr:
    num_neighbors: 16
    neighbour_dilation: 4
    local_channels: [32, 64, 96]
    attention_channels: 96
loss:
  weight_similarity: 1.0
train:
  lr: 0.001
  warmup_steps: 200
  bf16: true
  early_num_points: 512
  early_steps: 1000
