# The compact recipe (config/train_compact.yaml) with a schedule that ends where the budget does:
# one cosine decay of the learning rate over 10 epochs (stepped per epoch, from 1e-3 to 2.4e-5
# in the last), about 56 minutes on a 2-core CPU with both threads to itself. Measured against
# train_compact.yaml (whose first restart comes after 40 epochs, so it is still at 85 % of its
# learning rate after an hour): from scratch, 60 minutes each, TO with noise on the 448
# held-out pairs, 7.34 / 5.01 deg mean / median against 6.92 / 3.97 deg, so annealing within
# the hour does not pay and train_compact.yaml stays the default (session 5, issue 9).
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
  early_num_points: 512
  early_steps: 1000
  epochs: 10
  restart_first: 10
  restart_mult: 1
